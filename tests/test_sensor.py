import numpy as np
import pytest
from scipy import integrate, stats

from jaxpose.render.sensor import PAPER_VARIANCES, gaussian_noise


def _clipped_normal_moments(mu, sigma):
    """Mean and variance of clip(mu + sigma Z, 0, 1) by quadrature (independent of scikit-image)."""

    def moment(k):
        inner = integrate.quad(lambda x: x**k * stats.norm.pdf(x, mu, sigma), 0, 1)[0]
        return inner + 1.0 * stats.norm.sf(1, mu, sigma)  # the mass clipped to 1 (the mass at 0 adds 0)

    m1, m2 = moment(1), moment(2)
    return m1, m2 - m1**2


@pytest.mark.parametrize("name", list(PAPER_VARIANCES))
def test_noise_has_the_papers_variance(name):
    var = PAPER_VARIANCES[name]
    images = np.full((8, 64, 64), 128, np.uint8)
    noisy = gaussian_noise(images, var, seed=1).astype(float) / 255
    mean, expected_var = _clipped_normal_moments(128 / 255, np.sqrt(var))
    assert noisy.mean() == pytest.approx(mean, abs=0.004)
    assert noisy.var() == pytest.approx(expected_var + 1 / (12 * 255**2), rel=0.03)
    # a grey far from the clip limits sees the unclipped variance
    if var == 0.01:
        assert noisy.var() == pytest.approx(var, rel=0.05)


def test_noise_is_deterministic_per_image_index():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (5, 16, 16), dtype=np.uint8)
    batch = gaussian_noise(images, 0.05, seed=3, indices=np.arange(10, 15))
    alone = gaussian_noise(images[2:3], 0.05, seed=3, indices=np.array([12]))
    np.testing.assert_array_equal(batch[2], alone[0])
    assert not np.array_equal(batch[0], batch[1])
    assert not np.array_equal(batch, gaussian_noise(images, 0.05, seed=4, indices=np.arange(10, 15)))


def test_zero_variance_is_identity_and_bad_values_are_refused():
    images = np.random.default_rng(1).integers(0, 256, (2, 8, 8), dtype=np.uint8)
    np.testing.assert_array_equal(gaussian_noise(images, 0.0), images)
    with pytest.raises(ValueError, match="variance"):
        gaussian_noise(images, -0.1)
    with pytest.raises(ValueError, match="uint8"):
        gaussian_noise(images.astype(float), 0.1)
