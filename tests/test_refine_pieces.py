"""The refinement's parts on their own, without GL: the config's checks, the hypotheses' bookkeeping, the numpy
rotations against scipy, the camera's back-projection against its projection, and a piece that plugs in."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.pose import rotations
from jaxpose.pose.camera import PAPER_CAMERA, project
from jaxpose.refine import (
    FlipConfig,
    Hypotheses,
    RefineConfig,
    Refiner,
    SearchConfig,
)


def _scipy_wxyz(m: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(m).as_quat()[..., [3, 0, 1, 2]]
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def test_matrix_to_quat_is_scipys_bit_for_bit_also_for_float32_matrices_and_half_turns():
    R = Rotation.random(2000, random_state=3).as_matrix()
    half_turns = np.stack([np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)])
    for m in (R, R.astype(np.float32).astype(np.float64), half_turns):
        np.testing.assert_array_equal(rotations.matrix_to_quat(m), _scipy_wxyz(m))
    q = Rotation.random(50, random_state=4).as_quat()[:, [3, 0, 1, 2]]
    np.testing.assert_allclose(
        rotations.quat_to_matrix(q), Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=1e-12
    )
    with pytest.raises(ValueError, match="non-positive determinant"):
        rotations.matrix_to_quat(np.diag([1.0, 1.0, -1.0]))


def test_rotation_between_takes_a_onto_b_by_the_least_angle():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    q = rotations.rotation_between(a, b)
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    unit = b / np.linalg.norm(b, axis=1, keepdims=True)
    np.testing.assert_allclose(r.apply(a / np.linalg.norm(a, axis=1, keepdims=True)), unit, atol=1e-12)
    cos = np.einsum("ki,ki->k", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    np.testing.assert_allclose(r.magnitude(), np.arccos(np.clip(cos, -1, 1)), atol=1e-9)


def test_the_cube_rotations_are_the_23_other_elements_of_scipys_octahedral_group():
    ours = rotations.cube_rotations()
    theirs = Rotation.create_group("O").as_quat()[:, [3, 0, 1, 2]]
    theirs = theirs[np.abs(theirs[:, 0]) < 1 - 1e-9]  # without the identity
    assert len(ours) == 23 == len(theirs)
    assert np.all(np.max(np.abs(ours @ theirs.T), axis=1) > 1 - 1e-12)  # each of ours is one of theirs


def test_unproject_inverts_the_pinhole_projection():
    rng = np.random.default_rng(1)
    x = np.stack([rng.uniform(-1, 1, 30), rng.uniform(-1, 1, 30), rng.uniform(3, 12, 30)], axis=1)
    uv = np.asarray(project(PAPER_CAMERA, x, np.array([1.0, 0, 0, 0]), np.zeros(3)), np.float64)
    np.testing.assert_allclose(PAPER_CAMERA.unproject(uv, x[:, 2]), x, rtol=1e-5)
    np.testing.assert_allclose(PAPER_CAMERA.ray(uv)[:, 2], 1.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        PAPER_CAMERA.ray(np.zeros((4, 3)))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: RefineConfig(stages=((0.0, 5),)), "stages"),
        (lambda: RefineConfig(stages=()), "stages"),
        (lambda: RefineConfig(max_points=4), "max_points"),
        (lambda: RefineConfig(keep=0), "keep"),
        (lambda: RefineConfig(switch_margin=float("nan")), "switch_margin"),
        (lambda: RefineConfig(search={"keep": 3}), "SearchConfig"),
        (lambda: FlipConfig(below=1.5), "below"),
        (lambda: SearchConfig(steps=(10.0, -5.0)), "steps"),
        (lambda: SearchConfig(keep=2.5), "keep"),
    ],
)
def test_a_bad_setting_is_refused_naming_it(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_configs_are_frozen_and_replace_checks_again():
    config = RefineConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.keep = 5
    assert config.replace(keep=5).keep == 5 and config.keep == 3
    with pytest.raises(ValueError, match="keep"):
        config.replace(keep=-1)
    quick = config.without_fallbacks()
    assert quick.flips.below is None and quick.search.below is None and quick.search.keep == config.search.keep
    assert hash(config) == hash(RefineConfig())  # a settings value: equal configs are interchangeable


def _hyps(scores, start=None) -> Hypotheses:
    k = len(scores)
    s = np.asarray(scores, np.float64)
    return Hypotheses(
        np.tile([1.0, 0, 0, 0], (k, 1)),
        np.arange(3 * k, dtype=float).reshape(k, 3),
        s,
        s,
        s,
        s,
        s,
        s,
        s,
        np.arange(k) if start is None else np.asarray(start),
    )


def test_hypotheses_keep_the_better_per_hypothesis_by_a_margin_and_never_write_in_place():
    a, b = _hyps([0.5, 0.9, 0.2]), _hyps([0.55, 0.5, 0.9], start=[-1, -1, -1])
    kept = a.better(b, margin=0.1)
    np.testing.assert_array_equal(kept.score, [0.5, 0.9, 0.9])  # 0.55 is not 0.1 higher than 0.5
    np.testing.assert_array_equal(kept.start, [0, 1, -1])
    moved = a.at(1, score=0.1)
    assert moved.score[1] == 0.1 and a.score[1] == 0.9
    assert a.best == 1 and a.top == 0.9 and len(a.take([2, 0])) == 2 and a.take([2, 0]).start.tolist() == [2, 0]


class _Nudge:
    """A piece from outside the package: a 'finish' that moves the answer 1 cm along x."""

    name, role = "nudge", "finish"

    def wanted(self, hyps, obs):
        return True

    def __call__(self, fitter, hyps, obs):
        return hyps.at(hyps.best, t=hyps.t[hyps.best] + [0.01, 0.0, 0.0])


def test_a_new_piece_plugs_into_the_refiner_and_a_malformed_one_is_refused():
    from jaxpose.render import scene

    model = scene.tango()
    with Refiner(model) as base:
        q, t = np.array([[0.9, 0.1, 0.3, 0.2]]), np.array([[0.0, 0.0, 7.0]])
        image = base.renderer.render(q / np.linalg.norm(q), t)[0]
        plain = base.with_config(base.config.without_fallbacks(), pieces=()).refine(image, q, t)
        nudged = base.with_config(base.config.without_fallbacks(), pieces=(_Nudge(),)).refine(image, q, t)
        np.testing.assert_allclose(nudged.t - plain.t, [0.01, 0.0, 0.0], atol=1e-12)
        with pytest.raises(ValueError, match="role"):
            base.with_config(base.config, pieces=(object(),))
    # the shared renderer was the first refiner's: closing the others left it open until then


def _solver_problem(k: int = 3):
    """K hypotheses of 40 body points each against a look-up table whose every pixel holds one edge line."""
    import jax.numpy as jnp

    from jaxpose.refine.edges import BINS

    rng = np.random.default_rng(5)
    P = jnp.asarray(rng.uniform(-0.5, 0.5, (k, 40, 3)))
    n0 = jnp.asarray(np.tile([0.6, 0.8], (k, 40, 1)))
    w0 = jnp.ones((k, 40))
    side = 64
    table = np.tile(np.array([[113.0, 113.0, 0.6, 0.8]]), (BINS * side * side, 1))
    lookup = (jnp.asarray([81, 81], jnp.int32), jnp.asarray(table))
    R = jnp.asarray(Rotation.random(k, random_state=6).as_matrix())
    t = jnp.asarray(np.tile([0.05, -0.02, 6.0], (k, 1)))
    return R, t, (P, n0, w0), lookup


def test_the_solver_composes_with_jit_vmap_and_grad():
    """The JAX solver in the sweep the pose layer passes (tests/test_pose_transforms.py): jit equals the plain call,
    vmap over hypotheses equals them one by one, and the gradient of the robust cost is finite and is the
    Jacobian's J^T W r (the point-to-line residuals are smooth where the table holds one line)."""
    import jax
    import jax.numpy as jnp

    from jaxpose.refine import solver

    with jax.enable_x64(True):
        R, t, (P, n0, w0), lookup = _solver_problem()
        cam = PAPER_CAMERA.intrinsics
        one = [solver.solve(R[i], t[i], (P[i], n0[i], w0[i]), lookup, cam, 2.0, 4) for i in range(3)]
        many = solver.solve_many(R, t, (P, n0, w0), lookup, cam, 2.0, 4)
        for i in range(3):
            for a, b in zip(one[i], many, strict=True):
                np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-9, atol=1e-12)
        jitted = jax.jit(solver.solve, static_argnames=("cam", "iterations"))
        for a, b in zip(jitted(R[0], t[0], (P[0], n0[0], w0[0]), lookup, cam, 2.0, 4), one[0], strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)

        def cost(dt):
            r, w, _, _ = solver.residuals(R[0], t[0] + dt, (P[0], n0[0], w0[0]), lookup, cam)
            return 0.5 * jnp.sum(w * r * r)

        g = jax.grad(cost)(jnp.zeros(3))
        r, w, J, _ = solver.residuals(R[0], t[0], (P[0], n0[0], w0[0]), lookup, cam)
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_allclose(np.asarray(g), np.asarray((w * r) @ J[:, 3:]), rtol=1e-6, atol=1e-9)


def test_the_score_is_iou_times_chamfer_times_shading_and_geometry_alone_when_asked():
    """Render and compare on arrays, without GL: a lit square against the same square shifted 3 px with its
    shading reversed. The score is IoU x (1 - chamfer) x NCC, lower for the reversed shading; with
    ``ScoreConfig(shading=False)`` the geometry alone, the same for both."""
    from scipy.ndimage import gaussian_filter

    from jaxpose.refine import ScoreConfig, image_edges
    from jaxpose.refine.score import score

    image = np.zeros((64, 64))
    image[20:44, 20:44] = np.linspace(0.3, 0.9, 24)[None, :]
    feats = image_edges(image)
    render = np.zeros((2, 64, 64))
    render[0, 20:44, 23:47] = np.linspace(0.3, 0.9, 24)[None, :]
    render[1, 20:44, 23:47] = np.linspace(0.9, 0.3, 24)[None, :]  # the same outline, the faces' shading reversed
    masks = render > 0.02
    smooth = gaussian_filter(render, (0, feats.smoothing, feats.smoothing))
    chamfer = np.array([0.1, 0.1])
    iou = (masks & feats.mask).sum(axis=(1, 2)) / (masks | feats.mask).sum(axis=(1, 2))
    overlap, ncc, full = score((masks, smooth, np.zeros(2)), feats, chamfer)
    _, _, geometry = score((masks, smooth, np.zeros(2)), feats, chamfer, ScoreConfig(shading=False))
    np.testing.assert_allclose(overlap, iou, rtol=0.05)
    np.testing.assert_allclose(geometry, overlap * 0.9)
    np.testing.assert_allclose(full, overlap * 0.9 * np.maximum(ncc, 0))
    assert ncc[0] > ncc[1] and full[0] > full[1] and geometry[1] == geometry[0]  # only the shading tells them apart
    with pytest.raises(ValueError, match="shading"):
        ScoreConfig(shading=1)
