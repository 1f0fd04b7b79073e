"""The sensor model the refinement reads images through: white noise clipped to 0..1, measured from the image.

The datasets' noisy images (gaussian-1..10) are a render plus white noise, clipped to 0..1, so black space reads
max(0, n). The noise is read from that clipped background (:func:`noise_sigma`), a noisy image is smoothed more
(:func:`smoothing_for`) and its foreground cut above the smoothed background's level
(:func:`foreground_threshold`), and every render of a hypothesis is read as the noisy sensor would on average
(:func:`observed`, :func:`read_renders`) before it is compared with the image. Pure numpy and scipy.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from jaxpose.refine.masks import box

__all__ = [
    "foreground_threshold",
    "noise_gain",
    "noise_sigma",
    "observed",
    "observed_variance",
    "read_renders",
    "render_level",
    "smoothing_for",
]


def _quantile_levels(values: np.ndarray, p: float) -> float:
    """The ``p`` quantile of intensities (0..1) read on the sensor's 256 levels, interpolated within the level
    where the distribution crosses ``p`` (each level holds the readings within half a step of it): a plain
    quantile of uint8 data is off by up to half a step, a tenth of a small sigma."""
    levels = np.rint(np.asarray(values, np.float64) * 255.0).astype(np.int64)
    lo = max(int(levels.min()), 0)
    cdf = np.cumsum(np.bincount(levels - lo)) / levels.size
    k = int(np.searchsorted(cdf, p))  # first level (from lo) whose cdf reaches p
    if lo + k == 0:
        return 0.0  # level 0 also holds all that was clipped below it: nothing to interpolate
    below = cdf[k - 1] if k > 0 else 0.0
    frac = (p - below) / max(cdf[k] - below, 1e-12)
    return max((lo + k - 0.5 + frac) / 255.0, 0.0)


def noise_sigma(image: np.ndarray) -> float:
    """Standard deviation of white noise in an image (0..1 units).

    Against black space the sensor clips the noise at 0: a black pixel reads max(0, n), zero half of the time,
    and its quantiles are the noise's (the 75th is 0.6745 sigma). Where a fifth of the image or more lies in
    such clipped background (pixels whose 7 x 7 window is at least 40 % exact zeros: a lit target's pixels
    are seldom zero), sigma is read from those pixels' 75th percentile; a noise-free render's background is all
    zeros and gives 0. Elsewhere (no black background) it is Immerkaer's estimator: the median absolute
    Laplacian-like difference over the pixels whose neighbours are all unclipped, robust to the target's edges."""

    f = np.asarray(image, np.float64)
    background = _clipped_black(f)
    if background.mean() >= CLIPPED_SHARE:
        return _quantile_levels(f[background], 0.75) / 0.6745
    filtered = _filtered_black(f)
    if filtered is not None:
        return filtered
    unclipped = (f > 0) & (f < 1)
    live = (
        unclipped[1:-1, 1:-1] & unclipped[:-2, 1:-1] & unclipped[2:, 1:-1] & unclipped[1:-1, :-2] & unclipped[1:-1, 2:]
    )
    lap = f[1:-1, 1:-1] * 4 - f[:-2, 1:-1] - f[2:, 1:-1] - f[1:-1, :-2] - f[1:-1, 2:]
    vals = lap[live] if live.mean() > 0.2 else lap.reshape(-1)
    if vals.size == 0:
        return 0.0
    return float(np.median(np.abs(vals)) / 0.6745 / math.sqrt(20.0))


#: Black space under a filtered noise (:func:`_filtered_black`): pixels whose 15 x 15 neighbourhood's mean stays below
#: this level (a clipped noise of sigma 0.15 reads 0.06), at least ``BLACK_SHARE`` of the image, of which fewer than
#: ``BLACK_ZEROS`` read exactly 0.
BLACK_LEVEL, BLACK_SHARE, BLACK_ZEROS = 0.06, 0.2, 0.45
#: Black space under a clipped white noise (:func:`_clipped_black`) covering this share of the image or more is where
#: sigma is read from the quantile.
CLIPPED_SHARE = 0.2


def _clipped_black(f: np.ndarray) -> np.ndarray:
    """Black space under a clipped white noise: the pixels whose 7 x 7 window is at least 40 % exact zeros."""
    from scipy import ndimage

    return ndimage.uniform_filter((f <= 0).astype(np.float64), 7, mode="nearest") >= 0.4


def _filtered_black(f: np.ndarray) -> float | None:
    """sigma of a noise that was filtered after it was clipped (JPEG: its blocks keep their mean and lose the
    fine grain, so black space no longer reads 0 half of the time and neither the quantile nor Immerkaer's
    differences see the noise): read from the mean of black space, which a clipped white noise puts at
    sigma / sqrt(2 pi) and which such filters keep. Black space here: the pixels whose 15 x 15 neighbourhood is
    dim on average (no target, no Earth), at least ``BLACK_SHARE`` of the image, with under ``BLACK_ZEROS`` of
    them exactly 0 (else the image is the plain clipped noise that the quantile reads, or noise-free). None where
    no such black space is seen."""
    from scipy import ndimage

    dim = ndimage.uniform_filter(f, 15, mode="nearest") < BLACK_LEVEL
    if dim.mean() < BLACK_SHARE or np.mean(f[dim] <= 0) >= BLACK_ZEROS:
        return None
    return float(np.mean(f[dim]) * math.sqrt(2.0 * math.pi))


def smoothing_for(sigma: float) -> float:
    """The Gaussian's width (px) used on an image of noise ``sigma``: 0.7 px on clean images, up to 3 px."""
    return 0.7 + min(2.3, 18.0 * max(sigma, 0.0))


def foreground_threshold(sigma: float, smoothing: float) -> float:
    """The level (0..1) above which a pixel of an image smoothed by ``smoothing`` px, with noise ``sigma``, counts
    as the target's: 0.02, or, when that is higher, the level of smoothed black space plus five times the noise
    left on it. Black space with noise clipped at 0 is not black: its pixels are max(0, n), of mean 0.40 sigma
    and standard deviation 0.58 sigma, and a Gaussian of ``s`` px leaves 1 / (2 sqrt(pi) s) of that spread."""
    s = max(float(smoothing), 0.5)
    sigma = max(float(sigma), 0.0)
    return max(0.02, 0.40 * sigma + 5.0 * 0.58 * sigma / (2.0 * math.sqrt(math.pi) * s))


def _clipped_moments(x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The first two moments, E[c] and E[c^2], of c = clip(x + n, 0, 1) with n ~ N(0, sigma^2) (sigma > 0): the
    truncated moments of a standard normal on (a, b) = (-x / sigma, (1 - x) / sigma), plus P(x + n >= 1) for the
    readings clipped at 1."""
    from scipy.special import ndtr

    a, b = -x / sigma, (1.0 - x) / sigma
    pdf = 1.0 / math.sqrt(2.0 * math.pi)
    phi_a, phi_b = pdf * np.exp(-0.5 * a * a), pdf * np.exp(-0.5 * b * b)
    inside, above = ndtr(b) - ndtr(a), 1.0 - ndtr(b)
    first = x * inside + sigma * (phi_a - phi_b) + above
    second = x * x * inside + 2.0 * x * sigma * (phi_a - phi_b) + sigma * sigma * (inside + a * phi_a - b * phi_b)
    return first, second + above


def observed(image: np.ndarray, sigma: float) -> np.ndarray:
    """What a sensor with white noise ``sigma`` clipped to 0..1 reads on average where the noise-free image is
    ``image`` (0..1): the mean of clip(x + n, 0, 1), n ~ N(0, sigma^2). Renders of hypotheses go through it before
    they are compared with a noisy image, whose black space reads 0.40 sigma and whose dim faces read brighter
    than they are. The identity when ``sigma`` is 0."""
    x = np.asarray(image, np.float64)
    return x if sigma <= 0.0 else _clipped_moments(x, sigma)[0]


def observed_variance(image: np.ndarray, sigma: float) -> np.ndarray:
    """The variance of that reading, Var clip(x + n, 0, 1) with n ~ N(0, sigma^2), where the noise-free image is
    ``image`` (0..1): what a perfect fit leaves between a noisy image and :func:`observed` of its render, pixel by
    pixel (a clipped pixel varies less than one in mid-range). Zero when ``sigma`` is 0."""
    x = np.asarray(image, np.float64)
    if sigma <= 0.0:
        return np.zeros_like(x)
    first, second = _clipped_moments(x, sigma)
    return np.maximum(second - first**2, 0.0)


def render_level(level: float, sigma: float) -> float:
    """The noise-free intensity whose :func:`observed` reading under noise ``sigma`` is ``level``: where a render
    is cut to compare with a noisy image's foreground (``level`` itself when ``sigma`` is 0)."""
    if sigma <= 0.0:
        return float(level)
    lo, hi = -1.0, 1.0  # observed() rises monotonically; bisect
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(observed(np.array(mid), sigma)) < level else (lo, mid)
    return max(0.5 * (lo + hi), 0.0)


def noise_gain(image: np.ndarray, mask: np.ndarray, sigma: float, margin: int = 24) -> float:
    """The noise power of a noisy image (0..1) in its background, measured over predicted from ``sigma``: the
    background is black space away from the target's box (``margin`` px), where each pixel reads max(0, n)
    (and the sensor's rounding), whose variance ``sigma`` predicts as :func:`observed_variance` of 0.
    :func:`noise_sigma` reads sigma to a per cent or two (its quantile is read where black space is most often
    zero, a little low), which is 2-4 % of the noise power: where a dim target's whole signal is a few times the
    noise left after smoothing, that is enough to make a perfect fit look a tenth worse. Raw pixels, not smoothed
    ones: 40000 of them pin the variance to about a per cent, where smoothing would leave a few hundred
    independent values. 1 where fewer than 2000 pixels qualify, and 1 where the noise was filtered after it was
    clipped (JPEG, :func:`_filtered_black`): the filter takes most of the grain out of flat black space (a third of
    its power was left at JPEG quality 75) and less out of the target's detail, so black space no longer speaks for
    the target, and the white noise that sigma gives is the nearer model there (a fit at the truth then leaves no
    more than that noise)."""
    rows, cols = box(mask, margin)
    far = np.ones(image.shape, bool)
    far[rows, cols] = False
    predicted = float(observed_variance(np.array(0.0), sigma))
    if far.sum() < 2000 or predicted <= 0:
        return 1.0
    f = np.asarray(image, np.float64)
    if _clipped_black(f).mean() < CLIPPED_SHARE and _filtered_black(f) is not None:  # noise_sigma's filtered case
        return 1.0
    return float(np.var(f[far])) / predicted


@functools.lru_cache(maxsize=16)
def _noise_weights(shape: tuple[int, int], smoothing: float) -> tuple[np.ndarray, np.ndarray]:
    """How much of a pixel's white noise variance the whole image keeps after scipy's Gaussian of ``smoothing`` px
    (its default reflecting border): the sum over smoothed pixels of each weight squared, as a row factor (H,)
    and a column factor (W,) (the filter is separable). In the interior their product is the kernel's sum of
    squares, about 1 / (4 pi s^2); near the border the reflection counts a pixel twice and keeps more."""
    from scipy.ndimage import gaussian_filter1d

    return tuple(np.sum(gaussian_filter1d(np.eye(n), smoothing, axis=0) ** 2, axis=0) for n in shape)


def read_renders(
    images: np.ndarray, sigma: float, smoothing: float, gain: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Renders (K, H, W) uint8 as a sensor of white noise ``sigma`` reads them on average (K, H, W), and the squared
    residual a perfect fit would still leave against such an image once both are smoothed by ``smoothing`` px
    (K,), the noise power ``gain`` times what sigma predicts. A pixel's reading depends on its level alone: the
    256 levels are read once and looked up."""
    levels = np.arange(256) / 255.0
    rows, cols = _noise_weights(images.shape[1:], float(smoothing))
    noise = gain * np.einsum("r,krc,c->k", rows, observed_variance(levels, sigma)[images], cols)
    return observed(levels, sigma)[images], noise
