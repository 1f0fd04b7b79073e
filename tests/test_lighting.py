"""An image's lighting as a nuisance parameter: the renderer's surface pass, the fit, and a refiner not told the sun.

References: scipy's Rotation for the camera-frame normals of a box's faces, the renderer's own shading of a
specular-free model for the Lambertian relighting, scipy's SLSQP for the constrained least squares."""

import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from jaxpose.refine import LightingConfig, RefineConfig, Refiner, estimate_lighting
from jaxpose.refine.lighting import _fits, candidate_suns, turned_about
from jaxpose.render import Lighting, Renderer, scene
from jaxpose.render.scene import Material


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[[3, 0, 1, 2]]


@pytest.fixture(scope="module")
def box():
    """A 0.6 x 0.4 x 0.3 m box of one matte material (albedo 0.7, no specular, no texture)."""
    import trimesh

    mesh = trimesh.creation.box((0.6, 0.4, 0.3))
    model = scene.from_trimesh(mesh, name="box", smooth_angle_deg=0.0)
    mat = Material("matte", albedo=0.7, specular=0.0)
    return dataclasses.replace(model, parts=tuple(dataclasses.replace(p, material=mat) for p in model.parts))


POSE = Rotation.from_euler("xyz", [25.0, -35.0, 10.0], degrees=True)
T = np.array([0.05, -0.02, 2.5])


def test_the_surface_pass_gives_each_face_its_turned_normal_and_its_albedo(box):
    with Renderer(box) as r:
        normals, albedo = r.surface(_wxyz(POSE)[None], T[None])
        depth = r.depth(_wxyz(POSE)[None], T[None])[0]
    normals, albedo = normals[0], albedo[0]
    seen = np.isfinite(depth)
    from scipy.ndimage import binary_dilation

    assert np.all(albedo[~binary_dilation(seen)] == 0) and seen.sum() > 2000  # MSAA's coverage reaches 1 px out
    inner = seen & (np.linalg.norm(normals, axis=-1) > 0.999)  # away from MSAA's averaged rims
    assert np.allclose(albedo[inner], 0.7, atol=1e-3)
    faces = POSE.apply(np.vstack([np.eye(3), -np.eye(3)]))  # the box's face normals in the camera frame
    toward = faces[faces[:, 2] < 0]  # those facing the camera (it looks along +z)
    n = normals[inner]
    nearest = np.max(n @ toward.T, axis=1)
    assert np.all(nearest > 1 - 1e-4)  # every pixel's normal is one of the visible faces' normals
    assert len({int(np.argmax(v @ toward.T)) for v in n}) == len(toward)  # and each visible face shows


def test_lambert_on_the_surface_pass_is_the_renderer_s_own_shading(box):
    sun = np.array([0.4, -0.5, -0.75])
    sun /= np.linalg.norm(sun)
    q, t = _wxyz(POSE)[None], T[None]
    with Renderer(box) as r:
        normals, albedo = r.surface(q, t)
        lit = r.render(q, t, lighting=Lighting(sun=tuple(sun), frame="camera", intensity=1.0, ambient=0.0))[0]
    mine = np.clip(albedo[0] * np.maximum(normals[0] @ sun, 0.0), 0, 1) * 255
    inner = np.linalg.norm(normals[0], axis=-1) > 0.999
    assert np.abs(mine[inner] - lit[inner]).max() <= 1.0  # the 8-bit readout's rounding
    assert np.abs(mine - lit).mean() < 1.0  # rims included


def test_a_lighting_given_to_one_render_is_used_for_that_call_only(box):
    other = Lighting(sun=(0.3, -0.2, -0.9), frame="camera", intensity=0.9, ambient=0.2, shadows=False)
    q = np.stack([_wxyz(POSE), _wxyz(Rotation.from_euler("y", 40, degrees=True) * POSE)])
    t = np.stack([T, T])
    with Renderer(box) as mine, Renderer(box, lighting=other) as theirs:
        before = mine.render(q, t)
        told = mine.render(q, t, lighting=other)
        after = mine.render(q, t)
        assert told.tobytes() == theirs.render(q, t).tobytes()
    assert after.tobytes() == before.tobytes() and told.tobytes() != before.tobytes()


@pytest.mark.parametrize("seed", range(6))
def test_the_constrained_fit_is_the_constrained_least_squares_optimum(seed):
    rng = np.random.default_rng(seed)
    even = rng.uniform(0.2, 1.0, 60)
    lit = rng.uniform(0.0, 1.0, (5, 60))
    image = rng.uniform(0.0, 1.0) * even + rng.uniform(-0.5, 2.0) * lit[0] + rng.normal(0, 0.3, 60)
    ratio, most = 0.3, 1.5
    a, b, rss = _fits(even, lit, image, ratio, most)
    for j in range(len(lit)):

        def cost(x, j=j):
            return float(np.sum((x[0] * even + x[1] * lit[j] - image) ** 2))

        cons = [{"type": "ineq", "fun": lambda x: ratio * x[1] - x[0]}]
        ref = minimize(cost, [0.01, 0.1], bounds=[(0, None), (0, most)], constraints=cons, method="SLSQP")
        assert rss[j] <= ref.fun + 1e-6  # no worse than SLSQP's optimum...
        assert rss[j] == pytest.approx(cost([a[j], b[j]]), rel=1e-9)  # ...and the weights give it
        assert 0 <= a[j] <= ratio * b[j] + 1e-12 and b[j] <= most + 1e-12  # within the constraints


def test_the_candidates_are_spread_and_the_rings_are_at_their_step():
    d = candidate_suns(96)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.max(np.min(np.degrees(np.arccos(np.clip(d @ d.T - 2 * np.eye(96), -1, 1))), axis=1)) < 30
    ring = turned_about(np.array([0.0, 0.6, 0.8]), 8.0)
    assert np.allclose(np.degrees(np.arccos(np.clip(ring[1:] @ ring[0], -1, 1))), 8.0)
    near = candidate_suns(96, around=(0.0, 0.0, -1.0), tolerance_deg=30)
    assert np.all(near @ [0.0, 0.0, -1.0] >= np.cos(np.radians(30)) - 1e-12) and len(near) > 3


def test_the_fitted_lighting_reproduces_an_image_lit_by_another_sun(box):
    truth = Lighting(sun=(0.55, -0.45, -0.70), frame="camera", intensity=1.1, ambient=0.05, shadows=False)
    q, t = _wxyz(POSE), T
    with Renderer(box) as r:
        image = r.render(q[None], t[None], lighting=truth)[0] / 255.0
        mask = np.isfinite(r.depth(q[None], t[None])[0])
        (found,) = estimate_lighting(r, q, t, image, mask)
        again = r.render(q[None], t[None], lighting=dataclasses.replace(found.lighting, shadows=False))[0] / 255.0
        default = r.render(q[None], t[None])[0] / 255.0
    assert found.residual < 2e-3
    assert np.abs(again - image)[mask].mean() < 0.01  # its render explains the image...
    assert np.abs(default - image)[mask].mean() > 0.05  # ...which the renderer's default sun does not


def test_a_known_sun_keeps_the_fit_within_its_tolerance(box):
    truth = Lighting(sun=(0.55, -0.45, -0.70), frame="camera", intensity=1.1, ambient=0.05, shadows=False)
    q, t = _wxyz(POSE), T
    given = np.array([0.2, -0.3, -0.93])
    with Renderer(box) as r:
        image = r.render(q[None], t[None], lighting=truth)[0] / 255.0
        mask = np.isfinite(r.depth(q[None], t[None])[0])
        (found,) = estimate_lighting(r, q, t, image, mask, LightingConfig(tolerance_deg=10.0), around=given)
    angle = np.degrees(np.arccos(np.clip(np.dot(found.lighting.sun, given / np.linalg.norm(given)), -1, 1)))
    assert angle <= 10.0 + 1e-6


def test_bad_lighting_settings_and_suns_are_refused(box):
    for bad in ({"estimate": 1}, {"directions": 0}, {"steps": (0.0,)}, {"tolerance_deg": 200.0}, {"blur": -1}):
        with pytest.raises(ValueError, match="LightingConfig"):
            LightingConfig(**bad)
    with pytest.raises(ValueError, match="RefineConfig.lighting"):
        RefineConfig(lighting={"estimate": True})
    with Refiner(box) as ref:
        image = ref.renderer.render(_wxyz(POSE)[None], T[None])[0]
        for sun in ((0.0, 0.0, 0.0), (1.0, np.nan, 0.0), (1.0, 0.0)):
            with pytest.raises(ValueError, match="sun must be"):
                ref.refine(image, _wxyz(POSE), T, sun=sun)


def test_a_refiner_not_told_the_sun_holds_where_the_assumed_sun_walks_away():
    """The domain-shift measurement's image 1 (experiments/domain_shift.py: another sun, camera frame), from the
    truth turned by 10 deg with the range 5 % long: the refiner's own sun walks off; fitted lighting holds."""
    from jaxpose.datasets.trajectory import flight_set_poses

    poses = flight_set_poses(40, seed=3, trajectories=10)
    q, t = np.asarray(poses["q"][1], np.float64), np.asarray(poses["t"][1], np.float64)
    truth = Rotation.from_quat(q[[1, 2, 3, 0]])
    q0, t0 = _wxyz(Rotation.from_rotvec(np.radians(10.0) * np.array([0.6, -0.64, 0.48])) * truth), 1.05 * t
    other = Lighting(sun=(0.55, -0.45, -0.70), frame="camera", intensity=1.1, ambient=0.05)
    tango = scene.tango()
    with Renderer(tango, lighting=other) as r:
        image = r.render(q[None], t[None])[0]
    config = RefineConfig(lighting=LightingConfig(estimate=True)).without_fallbacks()
    errors = {}
    with Refiner(tango, config=config.replace(lighting=LightingConfig())) as assumed:
        errors["assumed"] = assumed.refine(image, q0, t0)
        with assumed.with_config(config) as fitted:
            errors["fitted"] = fitted.refine(image, q0, t0)
    deg = {k: np.degrees((Rotation.from_quat(v.q[[1, 2, 3, 0]]).inv() * truth).magnitude()) for k, v in errors.items()}
    assert deg["fitted"] < 1.0 and errors["fitted"].converged
    assert deg["assumed"] > 3 * deg["fitted"]
    assert errors["assumed"].lighting is None
    light = errors["fitted"].lighting
    assert light.frame == "camera" and np.dot(light.sun, other.sun) / np.linalg.norm(other.sun) > 0.8


def test_an_image_the_refiner_s_own_lighting_explains_gets_the_answer_it_always_got():
    """Estimating is tried only where the refiner's own lighting does not explain the image: on its own renders
    the answer is bit for bit the one without estimating (no worse on the unshifted sets, by construction)."""
    from jaxpose.datasets.trajectory import flight_set_poses

    poses = flight_set_poses(40, seed=3, trajectories=10)
    tango = scene.tango()
    config = RefineConfig().without_fallbacks()
    with (
        Refiner(tango, config=config) as plain,
        plain.with_config(config.replace(lighting=LightingConfig(estimate=True))) as estimating,
    ):
        for i in (3, 6):
            q, t = np.asarray(poses["q"][i], np.float64), np.asarray(poses["t"][i], np.float64)
            image = plain.renderer.render(q[None], t[None])[0]
            q0 = _wxyz(
                Rotation.from_rotvec(np.radians(8.0) * np.array([0.0, 0.6, 0.8])) * Rotation.from_quat(q[[1, 2, 3, 0]])
            )
            a, b = plain.refine(image, q0, 1.05 * t), estimating.refine(image, q0, 1.05 * t)
            assert a.converged and a.score >= LightingConfig().trust
            assert a.q.tobytes() == b.q.tobytes() and a.t.tobytes() == b.t.tobytes() and b.lighting is None
