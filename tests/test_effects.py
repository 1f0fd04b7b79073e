"""Camera effects (jaxpose.render.effects) against independent references: scipy's Gaussian filter, the geometry
of a blurred point, the noise's measured statistics, Pillow's JPEG; under jit and vmap; reproducible per image."""

import dataclasses
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from jaxpose.render import effects


def _scene(seed: int = 0, shape=(40, 48)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = ndimage.gaussian_filter(rng.uniform(size=shape), 2.0)
    return ((x - x.min()) / (x.max() - x.min())).astype(np.float32)


@pytest.mark.parametrize("sigma", [0.5, 0.8, 1.5])
def test_the_gaussian_blur_is_scipys_with_its_reflected_border(sigma):
    image = _scene()
    expected = ndimage.gaussian_filter(image.astype(np.float64), sigma, mode="reflect", truncate=6.0 / sigma)
    np.testing.assert_allclose(np.asarray(effects.gaussian_blur(image, sigma)), expected, atol=2e-6)
    np.testing.assert_array_equal(np.asarray(effects.gaussian_blur(image, 0.0)), image)


def test_blurs_keep_the_light_and_spread_a_point_as_their_geometry_says():
    point = np.zeros((41, 41), np.float32)
    point[20, 20] = 1.0
    disk = np.asarray(effects.defocus_blur(point, 3.0))
    assert disk.sum() == pytest.approx(1.0, abs=1e-5)
    assert (disk > 0.5 * disk.max()).sum() == pytest.approx(np.pi * 3.0**2, rel=0.25)  # a disk of radius 3
    line = np.asarray(effects.motion_blur(point, 8.0, np.pi / 2))  # along v
    assert line.sum() == pytest.approx(1.0, abs=1e-5)
    rows, cols = np.nonzero(line > 1e-3)
    assert set(cols) == {20} and rows.min() == pytest.approx(16, abs=1) and rows.max() == pytest.approx(24, abs=1)
    flat = np.full((20, 20), 0.3, np.float32)
    for out in (effects.gaussian_blur(flat, 1.2), effects.defocus_blur(flat, 2.0), effects.motion_blur(flat, 5, 1)):
        np.testing.assert_allclose(np.asarray(out), 0.3, atol=1e-6)


def test_the_noise_has_the_shot_and_read_variance_it_is_given_and_is_fixed_by_its_key():
    flat = jnp.full((200, 200), 0.5)
    out = np.asarray(effects.sensor_noise(flat, jax.random.key(1), full_well=1000.0, read_sigma=0.01))
    assert out.std() == pytest.approx(np.sqrt(0.5 / 1000 + 0.01**2), rel=0.03)
    assert out.mean() == pytest.approx(0.5, abs=1e-3)
    again = np.asarray(effects.sensor_noise(flat, jax.random.key(1), full_well=1000.0, read_sigma=0.01))
    np.testing.assert_array_equal(out, again)
    dark = np.asarray(effects.sensor_noise(jnp.zeros((100, 100)), jax.random.key(2), full_well=1000.0, read_sigma=0))
    np.testing.assert_array_equal(dark, 0.0)  # no signal, no shot noise


def test_exposure_gamma_bloom_and_erasing_do_what_they_say():
    image = _scene(1)
    np.testing.assert_allclose(
        np.asarray(effects.exposure_gamma(image, 1.3, 0.8)), np.clip(image * 1.3, 0, 1) ** 0.8, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_array_equal(np.asarray(effects.bloom(image, strength=0.0)), image)
    bright = np.zeros((30, 30), np.float32)
    bright[15, 15] = 1.0
    spilled = np.asarray(effects.bloom(bright, threshold=0.5, strength=2.0, sigma=2.0))
    assert spilled[15, 18] > 0 and spilled[15, 15] == 1.0
    erased = np.asarray(effects.random_erase(image, jax.random.key(3), probability=1.0, max_share=0.2))
    changed = erased != image
    assert 0 < changed.mean() <= 0.2 and len(np.unique(erased[changed])) == 1
    np.testing.assert_array_equal(np.asarray(effects.random_erase(image, jax.random.key(3), probability=0.0)), image)


def test_the_effects_jit_and_vmap_to_the_image_by_image_answer():
    batch = np.stack([_scene(i) for i in range(3)])
    for fn in (
        lambda x: effects.gaussian_blur(x, 0.9),
        lambda x: effects.defocus_blur(x, 1.5),
        lambda x: effects.motion_blur(x, 3.0, 0.4),
        lambda x: effects.bloom(effects.exposure_gamma(x, 1.2, 0.7), strength=0.3),
    ):
        one = np.stack([np.asarray(fn(x)) for x in batch])
        np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(fn))(batch)), one, atol=1e-6)


def test_jpeg_is_pillows():
    images = np.stack([np.rint(255 * _scene(i)).astype(np.uint8) for i in range(2)])
    out = effects.jpeg(images, 60)
    for image, got in zip(images, out, strict=True):
        buf = io.BytesIO()
        Image.fromarray(image).save(buf, format="JPEG", quality=60)
        np.testing.assert_array_equal(got, np.asarray(Image.open(buf)))
    with pytest.raises(ValueError, match="JPEG quality"):
        effects.jpeg(images, 0)


def test_a_stack_is_reproducible_per_image_whatever_the_batch_and_none_is_the_identity():
    images = np.stack([np.rint(255 * _scene(i)).astype(np.uint8) for i in range(4)])
    strong = effects.PRESETS["strong"]
    whole = strong.apply(images, seed=5, indices=np.arange(10, 14))
    shuffled = strong.apply(images[[2, 3, 0, 1]], seed=5, indices=np.array([12, 13, 10, 11]))
    np.testing.assert_array_equal(whole[[2, 3, 0, 1]], shuffled)  # each image's own draw, wherever it sits
    assert not np.array_equal(whole, strong.apply(images, seed=6, indices=np.arange(10, 14)))
    assert np.abs(whole.astype(int) - images).mean() > 1  # it did something
    np.testing.assert_array_equal(effects.PRESETS["none"].apply(images), images)
    # the per-image chain for one's own JAX code: vmapped with the same keys, it is what apply gives before JPEG
    no_jpeg = dataclasses.replace(strong, jpeg_quality=None)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(5), i))(jnp.arange(10, 14))
    by_hand = np.asarray(jax.jit(jax.vmap(no_jpeg.one))(jnp.asarray(images, jnp.float32) / 255.0, keys))
    np.testing.assert_array_equal(by_hand, no_jpeg.apply(images, seed=5, indices=np.arange(10, 14)))
    mild = effects.PRESETS["mild"].apply(images)
    noise_free = effects.SensorStack(blur_sigma=0.8, gamma=0.8).apply(images)
    assert 1 < np.abs(mild.astype(int) - noise_free).mean() < 12  # the noise (0.02) and the JPEG


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"blur_sigma": 3.0}, "blur_sigma"),
        ({"gamma": (0.0, 1.0)}, "gamma"),
        ({"exposure": (1.5, 0.5)}, "exposure"),
        ({"erase": 2.0}, "erase"),
        ({"jpeg_quality": 100}, "jpeg_quality"),
    ],
)
def test_a_stack_refuses_strengths_it_cannot_apply(fields, match):
    with pytest.raises(ValueError, match=match):
        effects.SensorStack(**fields)
