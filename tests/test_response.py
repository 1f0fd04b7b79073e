"""A camera's response the refiner is not told: its noise read through a JPEG, its curve fitted, and a refinement
that reads every render through that curve.

References: the formula ``scale x r ** gamma`` evaluated by numpy on a render's own pixels (the curve the fit must
recover), Pillow's JPEG codec on clipped white noise of a known sigma (the noise reading), the truth's pose and
scipy's Rotation (the refined answer), and the refiner with the fit turned off (the same answers where the image
is the renderer's own)."""

import io

import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import gaussian_filter
from scipy.spatial.transform import Rotation

from jaxpose.datasets.trajectory import flight_set_poses
from jaxpose.refine import RefineConfig, Refiner, Response, ResponseConfig, fit_response
from jaxpose.refine.sensor import noise_gain, noise_sigma
from jaxpose.render import scene
from jaxpose.render.effects import SensorStack


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())))


@pytest.fixture(scope="module")
def poses():
    p = flight_set_poses(12, seed=3, trajectories=3)
    index = [0, 4]  # views the mild camera's noise and curve leave clear (fits within a degree)
    q, t = np.asarray(p["q"][index], np.float64), np.asarray(p["t"][index], np.float64)
    axes = np.random.default_rng(0).normal(size=(len(q), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q0 = _wxyz(Rotation.from_rotvec(np.radians(10.0) * axes) * Rotation.from_quat(q[:, [1, 2, 3, 0]]))
    with Refiner(scene.tango()) as refiner:
        yield {"refiner": refiner, "q": q, "t": t, "q0": q0, "t0": 1.05 * t, "clean": refiner.renderer.render(q, t)}


def test_the_table_is_the_formula_on_every_level_and_identity_is_near_identity():
    r = Response(1.3, 0.7)
    levels = np.arange(256) / 255.0
    np.testing.assert_array_equal(r.table(), np.rint(255 * np.minimum(1.3 * levels**0.7, 1.0)).astype(np.uint8))
    np.testing.assert_array_equal(Response().apply(np.arange(256, dtype=np.uint8)), np.arange(256))
    assert Response(1.05, 0.95).near_identity(0.1) and not Response(1.0, 0.8).near_identity(0.1)
    for bad in ({"scale": 0.0}, {"gamma": -1.0}, {"gamma": float("nan")}):
        with pytest.raises(ValueError, match="Response"):
            Response(**bad)
    with pytest.raises(ValueError, match="uint8"):
        r.apply(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="ResponseConfig.gamma"):
        ResponseConfig(gamma=(1.2, 2.0))


@pytest.mark.parametrize("scale,gamma", [(1.0, 0.8), (0.7, 1.5), (1.4, 1.0)])
def test_the_fit_recovers_a_curve_put_on_a_render(poses, scale, gamma):
    render = gaussian_filter(poses["clean"][0] / 255.0, 1.0)
    image = np.minimum(scale * render**gamma, 1.0)
    fitted, left = fit_response(image, render)
    assert fitted.gamma == pytest.approx(gamma, rel=0.04) and fitted.scale == pytest.approx(scale, rel=0.06)
    assert left < 0.05
    same, left = fit_response(render, render)
    assert same.near_identity(0.01) and left == pytest.approx(1.0)


@pytest.mark.parametrize("sigma", [0.02, 0.04])
def test_the_noise_under_a_jpeg_is_read_from_the_mean_of_black_space(sigma):
    rng = np.random.default_rng(1)
    image = np.zeros((227, 227))
    image[80:150, 70:160] = 0.5  # a target, so that black space is not the whole frame
    noisy = np.rint(255 * np.clip(image + rng.normal(0, sigma, image.shape), 0, 1)).astype(np.uint8)
    assert noise_sigma(noisy / 255.0) == pytest.approx(sigma, rel=0.05)  # plain clipped noise: as before
    for quality in (75, 90):
        coded = _jpeg(noisy, quality) / 255.0
        # JPEG keeps a block's mean and loses its grain: sigma is read from black space's mean, sigma / sqrt(2 pi)
        assert noise_sigma(coded) == pytest.approx(sigma, rel=0.35), quality
        # ... and the noise it leaves is that white noise's, not the quieter black space's
        assert noise_gain(coded, image > 0, noise_sigma(coded)) == 1.0


def test_the_renderers_own_images_give_the_same_answers_with_the_fit(poses):
    """A render, and a render with the white noise of the paper's noisy sets (gaussian-*): no curve is fitted."""
    refiner = poses["refiner"]
    off = refiner.with_config(RefineConfig(response=ResponseConfig(estimate=False)))
    noise = np.random.default_rng(2).normal(0, 0.02, poses["clean"][0].shape)
    noisy = np.rint(255 * np.clip(poses["clean"][0] / 255.0 + noise, 0, 1)).astype(np.uint8)
    for image in (poses["clean"][0], noisy):
        a = refiner.refine(image, poses["q0"][0], poses["t0"][0])
        b = off.refine(image, poses["q0"][0], poses["t0"][0])
        assert a.response is None
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.t, b.t)
        assert a.score == b.score and a.converged == b.converged


def test_a_camera_with_a_gamma_and_a_jpeg_is_refined_through_its_fitted_curve(poses):
    refiner = poses["refiner"]
    images = SensorStack(gamma=0.8, read_sigma=0.02, jpeg_quality=75).apply(poses["clean"])
    off = refiner.with_config(RefineConfig(response=ResponseConfig(estimate=False)))
    errors, blind = [], []
    for k in range(len(images)):
        truth = Rotation.from_quat(poses["q"][k][[1, 2, 3, 0]])
        for who, out in ((errors, refiner), (blind, off)):
            o = out.refine(images[k], poses["q0"][k], poses["t0"][k])
            who.append(np.degrees((Rotation.from_quat(o.q[[1, 2, 3, 0]]).inv() * truth).magnitude()))
            if out is refiner:
                assert o.response is not None and o.response.gamma < 1.0, o.response  # brightened, as it was
                assert o.converged, o.reason
    assert max(errors) < 2.0, errors
    assert np.mean(errors) < np.mean(blind), (errors, blind)
