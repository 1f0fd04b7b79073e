"""Pose refinement (jaxpose.refine) on real renders: accuracy from the truth and from 10 degree seeds, off-centre
targets, the solver's Jacobian against finite differences, and inputs that must not crash or mislead."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.learn import metrics
from jaxpose.pose.camera import PAPER_CAMERA
from jaxpose.refine import Refiner, SearchConfig, image_edges, starts_from_labels
from jaxpose.render import scene


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


@pytest.fixture(scope="module")
def refiner():
    with Refiner(scene.tango()) as r:
        yield r


@pytest.fixture(scope="module")
def near_set(refiner):
    """Twelve random attitudes on the boresight at 3-8 m, rendered as the datasets are (4x MSAA, default sun)."""
    n, rng = 12, np.random.default_rng(7)
    q = _wxyz(Rotation.random(n, random_state=7))
    t = np.stack([np.zeros(n), np.zeros(n), rng.uniform(3, 8, n)], axis=1)
    return q, t, refiner.renderer.render(q, t), rng


def test_seeded_at_the_truth_it_stays_within_half_a_degree(refiner, near_set):
    q, t, images, _ = near_set
    errors = []
    for i in range(len(q)):
        out = refiner.refine(images[i], q[i : i + 1], t[i : i + 1])
        assert out.converged, out.reason
        errors.append(float(metrics.rotation_error_deg(q[i], out.q)))
        assert np.linalg.norm(out.t - t[i]) / t[i, 2] < 0.01
    assert max(errors) < 0.5 and np.median(errors) < 0.3, errors


def test_from_a_10_degree_and_5_percent_range_seed_most_converge_below_2_degrees(refiner, near_set):
    q, t, images, rng = near_set
    axes = rng.normal(size=(len(q), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q0 = _wxyz(Rotation.from_rotvec(np.radians(10) * axes) * Rotation.from_quat(q[:, [1, 2, 3, 0]]))
    t0 = t * (1 + rng.choice([-0.05, 0.05], size=(len(q), 1)))
    assert np.allclose(metrics.rotation_error_deg(q, q0), 10.0, atol=1e-6)
    errors = np.array([metrics.rotation_error_deg(q[i], refiner.refine(images[i], q0[i], t0[i]).q) for i in range(12)])
    assert np.mean(errors < 2.0) >= 10 / 12, errors


def test_an_off_centre_target_gets_its_x_and_y_from_a_boresight_label(refiner):
    """The start is a label's pose (target on the boresight, the attitude seen there); the refinement must move
    the target to where it is in the image, 45 px off centre."""
    q_true = _wxyz(Rotation.from_euler("xyz", [30, -20, 50], degrees=True))
    t_true = np.array([0.55, -0.4, 6.0])
    image = refiner.renderer.render(q_true[None], t_true[None])[0]
    # the attitude a camera turned onto the target would see: the label's kind of attitude
    ray = t_true / np.linalg.norm(t_true)
    turn = Rotation.align_vectors([ray], [[0.0, 0.0, 1.0]])[0]
    q_seen = _wxyz(turn.inv() * Rotation.from_quat(q_true[[1, 2, 3, 0]]))
    feats = image_edges(image)
    q0, t0 = starts_from_labels(q_seen[None], [6.2], feats.centroid, PAPER_CAMERA, refiner.centre)
    assert abs(t0[0, 0] - t_true[0]) < 0.15 and abs(t0[0, 1] - t_true[1]) < 0.15  # the bearing, before refining
    out = refiner.refine(image, q0, t0, recentre=False, features=feats)
    assert np.linalg.norm(out.t[:2] - t_true[:2]) < 0.02, out.t
    assert metrics.rotation_error_deg(q_true, out.q) < 1.0


def test_q_and_minus_q_give_the_same_answer(refiner, near_set):
    q, t, images, _ = near_set
    a = refiner.refine(images[3], q[3], t[3])
    b = refiner.refine(images[3], -q[3], t[3])
    assert metrics.rotation_error_deg(a.q, b.q) < 1e-6 and np.allclose(a.t, b.t, atol=1e-9)


def test_the_best_of_several_hypotheses_wins_and_bad_ones_are_flagged(refiner, near_set):
    q, t, images, _ = near_set
    wrong = _wxyz(Rotation.from_euler("y", 150, degrees=True) * Rotation.from_quat(q[5, [1, 2, 3, 0]]))
    out = refiner.refine(images[5], np.stack([wrong, q[5], np.full(4, np.nan)]), np.stack([t[5], t[5], t[5]]))
    assert out.best == 1 and metrics.rotation_error_deg(q[5], out.q) < 0.5
    h = out.hypotheses
    assert np.isnan(h["score"][2]) and np.all(np.isnan(h["q"][2]))  # the NaN start is skipped, not refined
    assert h["score"][0] < h["score"][1]


def test_an_image_without_the_target_is_flagged_not_answered(refiner):
    out = refiner.refine(np.zeros((227, 227), np.uint8), [1.0, 0, 0, 0], [0, 0, 9.0])
    assert not out.converged and "no target" in out.reason and np.all(np.isnan(out.q)) and out.score == 0.0


def test_only_nan_hypotheses_are_flagged(refiner, near_set):
    _, _, images, _ = near_set
    out = refiner.refine(images[0], np.full((2, 4), np.nan), np.full((2, 3), 1.0))
    assert not out.converged and "no usable hypothesis" in out.reason and np.all(np.isnan(out.q))


@pytest.mark.parametrize(
    "q0, t0, message",
    [
        (np.zeros((0, 4)), np.zeros((0, 3)), "at least one hypothesis"),
        (np.ones((2, 4)), np.ones((3, 3)), "same number of hypotheses"),
    ],
)
def test_bad_hypothesis_lists_raise_a_clear_error(refiner, near_set, q0, t0, message):
    with pytest.raises(ValueError, match=message):
        refiner.refine(near_set[2][0], q0, t0)


def test_an_image_of_the_wrong_size_or_with_nan_pixels_is_refused(refiner):
    with pytest.raises(ValueError, match=r"image must be \(227, 227\)"):
        refiner.refine(np.zeros((100, 100), np.uint8), [1.0, 0, 0, 0], [0, 0, 9.0])
    bad = np.zeros((227, 227))
    bad[5, 5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        refiner.refine(bad, [1.0, 0, 0, 0], [0, 0, 9.0])


def test_the_solver_jacobian_is_the_finite_difference_of_its_residuals(refiner, near_set):
    """The analytic d r / d xi (xi: a turn of the body about its camera-frame origin, then a translation) against
    central differences of the residuals themselves, with maps whose every pixel holds one edge line (so the
    lookup is constant and r is smooth)."""
    import jax.numpy as jnp

    from jaxpose.pose.rotations import quat_to_matrix
    from jaxpose.refine.edges import BINS
    from jaxpose.refine.solver import exp_so3, residuals

    q, t, _, _ = near_set
    P, n0, w0, _ = refiner.edge_points(q[1:2], t[1:2])
    pts = (jnp.asarray(P[0]), jnp.asarray(n0[0]), jnp.ones_like(jnp.asarray(w0[0])))
    side = 256  # the whole image inside one window
    m = np.array([0.6, 0.8])
    table = np.tile(np.array([[100.0, 120.0, *m]]), (BINS * side * side, 1))
    maps = (jnp.zeros(2, jnp.int32), jnp.asarray(table))
    R, t1 = jnp.asarray(quat_to_matrix(q[1:2])[0]), jnp.asarray(t[1])
    cam = refiner.camera.intrinsics
    r, _, J, _ = residuals(R, t1, pts, maps, cam)

    def r_at(xi):
        return np.asarray(residuals(exp_so3(jnp.asarray(xi[:3])) @ R, t1 + xi[3:], pts, maps, cam)[0])

    h = 1e-6
    numeric = np.stack([(r_at(h * np.eye(6)[k]) - r_at(-h * np.eye(6)[k])) / (2 * h) for k in range(6)], axis=-1)
    live = np.asarray(w0[0]) > 0
    assert live.sum() > 100
    np.testing.assert_allclose(np.asarray(J)[live], numeric[live], rtol=1e-5, atol=1e-4)
    # and the residual is the point-to-line distance of the projection
    X = P[0] @ np.asarray(R).T + t[1]
    u = np.stack([cam[0] * X[:, 0] / X[:, 2] + cam[2], cam[1] * X[:, 1] / X[:, 2] + cam[3]], -1)
    np.testing.assert_allclose(np.asarray(r)[live], ((u - [100.0, 120.0]) @ m)[live], rtol=1e-9, atol=1e-9)


def test_the_depth_pass_agrees_with_the_pinhole_projection(refiner):
    """A camera straight above the panel: the depth at the panel centre's pixel is that point's camera z."""
    q = _wxyz(Rotation.from_euler("x", 180, degrees=True))
    t = np.array([0.0, 0.0, 5.0])
    depth = refiner.renderer.depth(q[None], t[None])[0]
    top = np.array([0.0, 0.0, 0.3215])  # the panel's top face (tango_keypoints 1-4 lie on it)
    x = Rotation.from_quat(q[[1, 2, 3, 0]]).apply(top) + t
    u, v = PAPER_CAMERA.fx * x[0] / x[2] + PAPER_CAMERA.cx, PAPER_CAMERA.fy * x[1] / x[2] + PAPER_CAMERA.cy
    assert depth[int(round(v)), int(round(u))] == pytest.approx(x[2], abs=2e-3)
    assert np.isinf(depth[0, 0])  # the corner sees space


@pytest.mark.parametrize("axis, seed", [("x", 10), ("y", 11), ("z", 11)])
def test_a_start_facing_the_wrong_way_is_caught_by_the_flip_retry(refiner, axis, seed):
    """A start turned 180 degrees about a body axis fits the outline badly (score well under 0.85); the retry
    over the cube's rotations finds the truth. Without the retry the answer stays flipped and is flagged."""
    q_true = Rotation.random(random_state=seed)
    q, t = _wxyz(q_true), np.array([0.0, 0.0, 7.0])
    image = refiner.renderer.render(q[None], t[None])[0]
    q0 = _wxyz(q_true * Rotation.from_euler(axis, 180, degrees=True))
    plain = refiner.with_config(refiner.config.without_fallbacks()).refine(image, q0, t)
    flips_only = refiner.config.replace(search=SearchConfig(below=None))
    out = refiner.with_config(flips_only).refine(image, q0, t)  # the flip retry alone
    assert metrics.rotation_error_deg(q, plain.q) > 90 and not plain.converged and plain.score < 0.85
    assert metrics.rotation_error_deg(q, out.q) < 0.5 and out.converged and out.best == -1
    # the records say which fallbacks ran and where the answer came from, and what its score is made of
    assert (plain.tried, plain.source, out.tried, out.source) == ((), "starts", ("flips",), "flips")
    for o in (plain, out):
        rec = o.as_record()
        assert rec["tried"] == list(o.tried) and rec["source"] == o.source
        expected = rec["iou"] * (1 - min(max(rec["chamfer"], 0), 1)) * max(rec["ncc"], 0)
        assert rec["score"] == pytest.approx(expected) and 0 <= rec["inliers"] <= 1


def test_a_stage_that_pulls_the_fit_off_the_target_does_not_become_the_answer(refiner, near_set, monkeypatch):
    """The score guard: the real solver, but its last stage's answers turned 25 degrees (as the edge objective
    does on a narrow basin). The answer is the best-scoring stage's pose, near the truth, not the turned one."""
    from jaxpose.refine import passes

    q, t, images, _ = near_set
    solve, last = passes.solve_many, refiner.config.stages[-1][0]
    turn = Rotation.from_euler("y", 25, degrees=True).as_matrix()

    def drifting(R0, t0, points, lookup, cam, scale, iterations):
        out = solve(R0, t0, points, lookup, cam, scale, iterations)
        return (turn @ out[0], *out[1:]) if scale == last else out

    monkeypatch.setattr(passes, "solve_many", drifting)
    plain = refiner.with_config(refiner.config.without_fallbacks())
    for i in range(3):
        out = plain.refine(images[i], q[i], t[i])
        assert metrics.rotation_error_deg(q[i], out.q) < 1.0 and out.score > 0.8, (i, out.score)
    never = plain.with_config(plain.config.replace(switch_margin=10.0))  # never switch back: the turned answers stand
    out = never.refine(images[0], q[0], t[0])
    assert metrics.rotation_error_deg(q[0], out.q) > 20 and out.score < 0.5


def test_refine_many_is_refine_image_by_image(refiner, near_set):
    q, t, images, _ = near_set
    many = refiner.refine_many(images[:2], q[:2, None], t[:2, None])
    for i, out in enumerate(many):
        one = refiner.refine(images[i], q[i], t[i])
        np.testing.assert_allclose(out.q, one.q, atol=1e-12)
        np.testing.assert_allclose(out.t, one.t, atol=1e-12)
    with pytest.raises(ValueError, match="refine_many needs images"):
        refiner.refine_many(images[:2], q[:3, None], t[:2, None])


def test_a_start_far_from_the_truth_is_rescued_by_the_global_search(refiner):
    """A start 90 degrees off about a tilted axis (outside the solver's basin, and not a flip of the truth): the
    score stays weak, so the silhouette search runs and finds the truth."""
    q_true = Rotation.random(random_state=21)
    q, t = _wxyz(q_true), np.array([0.0, 0.0, 6.0])
    image = refiner.renderer.render(q[None], t[None])[0]
    q0 = _wxyz(q_true * Rotation.from_rotvec(np.radians(90) * np.array([1.0, 1.0, 0.3]) / np.sqrt(2.09)))
    default = refiner.config.search.below
    plain = refiner.with_config(refiner.config.replace(search=SearchConfig(below=None))).refine(image, q0, t)
    out = refiner.refine(image, q0, t)
    assert metrics.rotation_error_deg(q, plain.q) > 20 and plain.score < default
    assert metrics.rotation_error_deg(q, out.q) < 2.0 and out.converged  # found: in the basin, at its floor


def test_the_search_finds_off_centre_targets_from_a_wrong_range_and_attitude(refiner):
    """No start near the truth, the wrong range (14 m for a target at 6.5 m) and the target 40 px off centre:
    each attitude of the search is put at the range and on the ray where its lit silhouette has the image's area
    and centroid, so the search still finds attitude and position on most of four attitudes, and a miss is
    flagged (not converged), never given as a confident answer."""
    found = 0
    for seed in (3, 4, 5, 6):
        q_true = Rotation.random(random_state=seed)
        q = _wxyz(q_true)
        t = np.array([0.0, 0.0, 6.5])
        t[:2] = np.array([40.0, -25.0]) / PAPER_CAMERA.fx * t[2]
        image = refiner.renderer.render(q[None], t[None])[0]
        q0 = _wxyz(q_true * Rotation.from_rotvec([0.0, 2.0, 0.4]))  # 117 degrees off
        out = refiner.refine(image, q0[None], np.array([[0.0, 0.0, 14.0]]))
        ok = metrics.rotation_error_deg(q, out.q) < 2.0 and np.linalg.norm(out.t - t) < 0.05 * np.linalg.norm(t)
        assert ok or not out.converged, (seed, out)
        found += bool(ok and out.converged)
    assert found >= 3


# --- noisy images (the gaussian-* sets: white noise clipped to 0..1 by the sensor) ----------------------------------


def test_the_noise_estimate_reads_the_noise_the_sensor_added(refiner, near_set):
    """noise_sigma against the standard deviation given to jaxpose.render.sensor.gaussian_noise (skimage's
    random_noise, clipped and rounded to uint8): black space keeps only half of the noise, which biased the
    old estimate low by about half."""
    from jaxpose.refine.sensor import noise_sigma
    from jaxpose.render import sensor

    _, _, images, _ = near_set
    assert noise_sigma(images[0] / 255.0) == 0.0  # a render has no noise
    for variance in (0.001, 0.01, 0.05):
        noisy = sensor.gaussian_noise(images[:4], variance, seed=3)
        for im in noisy:
            assert noise_sigma(im / 255.0) == pytest.approx(np.sqrt(variance), rel=0.08), variance


def test_observed_is_the_mean_of_the_clipped_noisy_reading():
    """observed(x, sigma) against a Monte Carlo mean of clip(x + n, 0, 1), and render_level as its inverse."""
    from jaxpose.refine.sensor import observed, render_level

    x = np.array([0.0, 0.03, 0.1, 0.5, 0.97, 1.0])
    draws = np.clip(x[:, None] + 0.1 * np.random.default_rng(0).standard_normal((len(x), 400_000)), 0.0, 1.0)
    assert np.allclose(observed(x, 0.1), draws.mean(axis=1), atol=1e-3)
    assert np.array_equal(observed(x, 0.0), x)
    for level in (0.05, 0.07, 0.2):
        assert float(observed(np.array(render_level(level, 0.1)), 0.1)) == pytest.approx(level, abs=1e-6)


def test_observed_variance_is_the_variance_of_the_clipped_noisy_reading():
    """observed_variance(x, sigma) against a Monte Carlo variance of clip(x + n, 0, 1): sigma^2 in mid-range, less
    where the clip bites (black space: max(0, n) varies by 0.58 sigma, so 0.34 sigma^2)."""
    from jaxpose.refine.sensor import observed_variance

    x = np.array([0.0, 0.03, 0.1, 0.5, 0.97, 1.0])
    for sigma in (0.1, 0.316):
        draws = np.clip(x[:, None] + sigma * np.random.default_rng(1).standard_normal((len(x), 400_000)), 0.0, 1.0)
        assert np.allclose(observed_variance(x, sigma), draws.var(axis=1), rtol=0.01, atol=2e-5), sigma
    assert observed_variance(np.array(0.5), 0.1) == pytest.approx(0.01, rel=1e-3)
    assert np.array_equal(observed_variance(x, 0.0), np.zeros_like(x))


def test_the_foreground_of_a_noisy_image_is_the_clean_targets(refiner, near_set):
    """Under noise of variance 0.01 the foreground found in the noisy image is the one found in the noise-free
    render read as that sensor would on average (observed) and looked at the same way, which is how the refiner
    compares its hypotheses (the old threshold, below the clipped noise's mean, made most of the image
    foreground)."""
    from jaxpose.refine.edges import look
    from jaxpose.refine.sensor import observed
    from jaxpose.render import sensor

    _, _, images, _ = near_set
    noisy = sensor.gaussian_noise(images[:6], 0.01, seed=5)
    for clean, im in zip(images[:6], noisy, strict=True):
        feats = image_edges(im)
        assert feats.sigma == pytest.approx(0.1, rel=0.05) and feats.mask_smoothing is not None
        _, truth = look(observed(clean / 255.0, feats.sigma), feats.smoothing, feats.level, feats.mask_smoothing)
        assert (feats.mask & truth).sum() / (feats.mask | truth).sum() > 0.85


def test_under_noise_a_10_degree_seed_converges_near_the_truth(refiner, near_set):
    """gaussian-1's noise (variance 0.01, a tenth of the intensity range) on 8 images of the near set at 3-8 m:
    from 10 deg / 5 % range seeds most end within 3 deg and 3 % of the range (6 of 8 when this was written;
    before the noise was read as the sensor clips it, the foreground was most of the image and the gaussian-1
    refinement converged on no image). A far target is about 30 px across, its faces at a tenth of the range lie
    under the noise: that is where the rest fail."""
    from jaxpose.render import sensor

    q, t, images, _ = near_set
    rng = np.random.default_rng(11)
    axes = rng.normal(size=(len(q), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q0 = _wxyz(Rotation.from_rotvec(np.radians(10) * axes) * Rotation.from_quat(q[:, [1, 2, 3, 0]]))
    t0 = t * (1 + rng.choice([-0.05, 0.05], size=(len(q), 1)))
    noisy = sensor.gaussian_noise(images, 0.01, seed=9)
    good = 0
    for i in range(8):
        out = refiner.refine(noisy[i], q0[i], t0[i])
        e_r = float(metrics.rotation_error_deg(q[i], out.q))
        good += e_r < 3.0 and np.linalg.norm(out.t - t[i]) / t[i, 2] < 0.03
    assert good >= 5, good


def test_the_noise_a_perfect_fit_leaves_is_what_noisy_images_of_its_render_leave(refiner, near_set):
    """The noise term of the score under noise (the squared residual a perfect fit still leaves once smoothed),
    against a Monte Carlo mean: 40 noisy copies of a render from the sensor itself (sensor.gaussian_noise:
    skimage's noise, clipped, rounded to uint8), each smoothed as the image is, against the render read through
    observed() and smoothed alike; from the image's own noise estimate (noise_sigma, a per cent or two low,
    corrected by the power measured in the background: noise_gain) and at the sensor's own sigma."""
    import dataclasses

    from scipy.ndimage import gaussian_filter

    from jaxpose.refine.sensor import observed
    from jaxpose.render import sensor

    q, t, images, _ = near_set
    noisy = sensor.gaussian_noise(np.repeat(images[2:3], 40, axis=0), 0.01, seed=4)
    measured = image_edges(noisy[0])
    assert measured.sigma != 0.1 and measured.noise_gain != 1.0
    for feats in (measured, dataclasses.replace(measured, sigma=0.1, noise_gain=1.0)):
        _, (_, smooth, noise) = refiner.fitter.views(q[2:3], t[2:3], feats, edges=False)
        expected = gaussian_filter(observed(images[2] / 255.0, 0.1), feats.smoothing)
        assert np.allclose(smooth[0], expected, atol=2e-3)  # the same render, read and smoothed the same way
        draws = [np.sum((gaussian_filter(im / 255.0, feats.smoothing) - expected) ** 2) for im in noisy]
        assert noise[0] == pytest.approx(np.mean(draws), rel=0.02), feats.sigma


def test_under_noise_the_score_ranks_the_truth_above_turned_and_look_alike_poses(refiner, near_set):
    """Under gaussian-1's noise the score is the render's pixel-by-pixel agreement with the image: near 1 at the
    truth, and falling as the pose turns away from it (5, 20 and 180 deg about the camera's x axis). On paper-scale
    gaussian-1 the silhouette score had ranked such a 180 deg look-alike above a fit at the truth on 25 dim
    targets (records of net1-gaussian-1 before this score)."""
    from jaxpose.refine.score import score as render_and_compare
    from jaxpose.render import sensor

    q, t, images, _ = near_set
    noisy = sensor.gaussian_noise(images[:6], 0.01, seed=6)
    high = 0
    for i in range(6):
        feats = image_edges(noisy[i])
        turns = Rotation.from_rotvec(np.radians([0.0, 5.0, 20.0, 180.0])[:, None] * [1.0, 0.0, 0.0])
        qs = _wxyz(turns * Rotation.from_quat(q[i, [1, 2, 3, 0]]))
        _, rendered = refiner.fitter.views(qs, np.repeat(t[i : i + 1], 4, axis=0), feats, edges=False)
        _, _, score = render_and_compare(rendered, feats, np.zeros(4))
        # image 4 shows a face the sun barely lights (a signal of about the noise's own power after smoothing):
        # its truth scores 0.89, a hair above the 5 deg turn, the noise's spread there
        assert score[0] > 0.8 and score[0] > score[1] - 0.01 and score[0] > score[2], (i, score)
        assert score[0] - score[3] > 0.05, (i, score)
        high += score[0] > 0.95
    assert high >= 5, high


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """scipy's angle between two wxyz attitudes, in degrees."""
    return float(
        np.degrees((Rotation.from_quat(a[[1, 2, 3, 0]]).inv() * Rotation.from_quat(b[[1, 2, 3, 0]])).magnitude())
    )


def test_under_noise_the_polish_moves_a_turned_pose_back_towards_the_truth(refiner, near_set):
    """The last step under noise (strategies.Polish, Levenberg-Marquardt on the pixels' residual): from the truth
    turned by 4 deg about a random axis (a fit drifted along the blurred edges, its position right), on 6 images
    under gaussian-1's noise, the polished pose explains more of the image, lies over 1 deg nearer the truth by
    scipy's rotation angle on most (5 of 6 when this was written: the target at 7.5 m stays about 4 deg off), and
    its score is the appearance of where it ended."""
    from jaxpose.refine import Hypotheses, Observation, Polish
    from jaxpose.refine.score import appearance, unexplained
    from jaxpose.refine.score import score as render_and_compare
    from jaxpose.render import sensor

    q, t, images, _ = near_set
    rng = np.random.default_rng(21)
    noisy = sensor.gaussian_noise(images[:6], 0.01, seed=12)
    nearer = 0
    for i in range(6):
        feats = image_edges(noisy[i])
        axis = rng.normal(size=3)
        turn = Rotation.from_rotvec(np.radians(4.0) * axis / np.linalg.norm(axis))
        q0 = _wxyz(turn * Rotation.from_quat(q[i, [1, 2, 3, 0]]))
        zero = np.zeros(1)
        res = Hypotheses(q0[None], t[i][None], zero, zero, zero, zero, zero, zero, zero, np.zeros(1, int))
        out = Polish(refiner.config.polish)(refiner.fitter, res, Observation.of(feats, refiner.config))
        poses = (np.stack([q0, out.q[0]]), np.stack([t[i], out.t[0]]))
        before, after = unexplained(*refiner.fitter.reads(*poses, feats), feats, signed=True)
        assert after < before, i
        _, rendered = refiner.fitter.views(out.q[:1], out.t[:1], feats, edges=False)
        assert out.score[0] == pytest.approx(float(render_and_compare(rendered, feats, np.zeros(1))[2][0]))
        assert out.score[0] == pytest.approx(float(appearance(rendered[1], rendered[2], feats)[0]))
        nearer += _angle_deg(out.q[0], q[i]) < _angle_deg(q0, q[i]) - 1.0
    assert nearer >= 4, nearer


def test_a_look_without_edges_has_the_same_smoothed_image_and_foreground(near_set):
    """The score's shortcut (``edges=False``: no ridges found) smooths and cuts a render exactly as the full look
    does, on a clean render (cropped to its box) and on one read through the noise of variance 0.01."""
    from jaxpose.refine.edges import look
    from jaxpose.refine.sensor import observed

    _, _, images, _ = near_set
    for image, args in (
        (images[0], (0.7, 0.02, None, False)),
        (observed(images[1] / 255.0, 0.1), (2.5, 0.09, 3.0, True)),
    ):
        (full, fg), (short, fg_short) = look(image, *args), look(image, *args, edges=False)
        assert len(full.u) > 50 and len(short.u) == 0
        np.testing.assert_array_equal(short.smooth, full.smooth)
        np.testing.assert_array_equal(fg_short, fg)


def test_centred_moves_an_off_centre_target_onto_the_centre_and_leaves_a_near_one_alone(refiner):
    """The same pixels, moved by whole pixels, black filled in; the shifted target's centroid lies on the centre
    and it looks as the same attitude does on the boresight (the camera turned onto it: foreground IoU > 0.9). A
    target within CENTRE_BEYOND of the centre and an empty image are left as they are."""
    from jaxpose.refine import CENTRE_BEYOND, centred

    q_true = _wxyz(Rotation.from_euler("xyz", [30, -20, 50], degrees=True))
    t_true = np.array([0.55, -0.4, 6.0])
    image = refiner.renderer.render(q_true[None], t_true[None])[0]
    out, (du, dv) = centred(image)
    assert abs(du) > 10 and abs(dv) > 10
    h, w = image.shape
    moved = np.zeros_like(image)
    rows, cols = np.nonzero(image)
    keep = (rows + dv >= 0) & (rows + dv < h) & (cols + du >= 0) & (cols + du < w)
    moved[rows[keep] + dv, cols[keep] + du] = image[rows[keep], cols[keep]]
    np.testing.assert_array_equal(out, moved)
    c = image_edges(out).centroid
    assert np.hypot(c[0] - (w - 1) / 2, c[1] - (h - 1) / 2) < 1.0
    # the boresight view of the same attitude: the camera turned onto the target
    turn = Rotation.align_vectors([t_true / np.linalg.norm(t_true)], [[0.0, 0.0, 1.0]])[0]
    q_seen = _wxyz(turn.inv() * Rotation.from_quat(q_true[[1, 2, 3, 0]]))
    centre_cam = Rotation.from_quat(q_seen[[1, 2, 3, 0]]).apply(refiner.centre)
    boresight = refiner.renderer.render(q_seen[None], (np.array([0, 0, np.linalg.norm(t_true)]) - centre_cam)[None])
    a, b = out > 5, centred(boresight[0], beyond=0.0)[0] > 5  # both with their lit centroid on the centre
    assert (a & b).sum() / (a | b).sum() > 0.9
    near = refiner.renderer.render(q_true[None], np.array([[0.0, 0.0, 6.0]]))[0]
    assert np.hypot(*(image_edges(near).centroid - (w - 1) / 2)) < CENTRE_BEYOND * w  # this view is near centre
    same, shift0 = centred(near)
    assert shift0 == (0, 0) and np.array_equal(same, near)
    blank = np.zeros_like(image)
    assert centred(blank)[1] == (0, 0)
    with pytest.raises(ValueError, match="beyond must be"):
        centred(image, beyond=-1)


def test_turned_view_is_the_render_of_the_camera_turned_onto_the_target(refiner):
    """The view of a camera turned about its centre onto the target (and zoomed) sees the same rays: rendering the
    pose that camera sees, with its focal length, gives the turned view up to resampling. The whole-pixel shift of
    ``centred`` is further from that render on a target 13 deg off the boresight. The turn's axis is
    perpendicular to the boresight and its angle is the centroid ray's off-axis angle (pinhole)."""
    from jaxpose.pose.camera import Camera
    from jaxpose.refine import centred, target_centroid, turned_view
    from jaxpose.render import Renderer

    cam = refiner.camera
    q_true = _wxyz(Rotation.from_euler("xyz", [40, 10, -60], degrees=True))
    t_true = np.array([1.3, -1.0, 7.0])
    image = refiner.renderer.render(q_true[None], t_true[None])[0]
    u, v = target_centroid(image)
    ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    for zoom in (1.0, 1.3, 0.8):
        view, turn = turned_view(image, cam, zoom=zoom)
        r = Rotation.from_quat(turn[[1, 2, 3, 0]])
        np.testing.assert_allclose(r.apply([0.0, 0.0, 1.0]), ray / np.linalg.norm(ray), atol=1e-9)
        assert abs(r.as_rotvec()[2]) < 1e-9  # the least turn: about an axis in the image plane
        seen_q = _wxyz(r.inv() * Rotation.from_quat(q_true[[1, 2, 3, 0]]))
        seen_t = r.inv().apply(t_true)
        zoomed = Camera(cam.width, cam.height, cam.fx * zoom, cam.fy * zoom, cam.cx, cam.cy)
        with Renderer(refiner.model, zoomed, lighting=refiner.renderer.lighting, samples=4) as other:
            expected = other.render(seen_q[None], seen_t[None])[0]
        a, b = view > 5, expected > 5
        iou = (a & b).sum() / (a | b).sum()
        diff = np.abs(view.astype(float) - expected).mean()  # grey levels per pixel, of 255
        assert iou > 0.93 and diff < 0.4, (zoom, iou, diff)  # measured 0.95-0.96 and 0.06-0.20
        if zoom == 1.0:
            shifted = centred(image, beyond=0.0)[0]
            s = shifted > 5
            assert (s & b).sum() / (s | b).sum() < iou and np.abs(shifted.astype(float) - expected).mean() > diff
    # near the centre it is not turned; with zoom 1 it is the image itself
    near = refiner.renderer.render(q_true[None], np.array([[0.0, 0.0, 7.0]]))[0]
    same, turn = turned_view(near, cam)
    assert same is near and np.array_equal(turn, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="zoom must be"):
        turned_view(image, cam, zoom=0.0)
    with pytest.raises(ValueError, match="the camera is"):
        turned_view(image[:100], cam)


def test_uint16_and_float_images_are_read_on_their_stated_scale(refiner, near_set):
    """The same render as uint8, as uint16 (x 257) and as float 0..1 gives the same answer from a 10 deg seed,
    converged each time (uint16 and 0..255 values were read as if they were 0..1 and flagged)."""
    q, t, images, _ = near_set
    turn = Rotation.from_rotvec([0.0, np.deg2rad(10.0), 0.0])
    q0 = _wxyz(turn * Rotation.from_quat(q[1][[1, 2, 3, 0]]))
    image = images[1]
    answers = [
        refiner.refine(x, q0, t[1] * 1.05)
        for x in (image, image.astype(np.uint16) * 257, image.astype(np.float32) / 255.0)
    ]
    for out in answers:
        assert out.converged
        assert metrics.rotation_error_deg(q[1], out.q) < 1.0
    assert metrics.rotation_error_deg(answers[0].q, answers[1].q) < 0.05
    assert metrics.rotation_error_deg(answers[0].q, answers[2].q) < 0.05


@pytest.mark.parametrize(
    "make, message",
    [
        (
            lambda im: im.astype(np.float64),
            r"float image must hold intensities in 0..1, this one spans 0..\d+ \(for 0..255 values divide by 255",
        ),
        (lambda im: im.astype(np.int32), "got int32"),
        (lambda im: im.astype(np.complex128) / 255, "got complex128"),
        (lambda im: im > 0, "got bool"),
    ],
)
def test_ambiguous_image_types_are_refused_naming_the_rule(refiner, near_set, make, message):
    with pytest.raises(ValueError, match=message):
        refiner.refine(make(near_set[2][0]), [1.0, 0, 0, 0], [0, 0, 6.0])


def test_start_layouts_are_not_regrouped_and_absurd_starts_are_skipped(refiner, near_set):
    q, t, images, _ = near_set
    with pytest.raises(ValueError, match=r"q0 must be \(4,\) or \(K, 4\), got shape \(4, 3\)"):
        refiner.refine(images[0], np.tile(q[0][:, None], (1, 3)), np.tile(t[0], (3, 1)))
    out = refiner.refine(images[0], np.stack([q[0] * 1e200, q[0]]), np.stack([t[0], [0.0, 0.0, 1e300]]))
    assert not out.converged and "no usable hypothesis" in out.reason and "half-diagonals" in out.reason
    out = refiner.refine(images[0], np.stack([q[0] * 1e200, q[0]]), np.stack([t[0], t[0]]))
    assert out.best == 1 and metrics.rotation_error_deg(q[0], out.q) < 0.5


def test_one_shot_refine_with_its_defaults_finds_the_pose(refiner):
    """refine(image, model) with no starts (numpy's reshape error before): a blind start, then the flip retry and
    the global search, to the truth that scipy drew."""
    from jaxpose.refine import refine

    truth = Rotation.random(random_state=1)
    t = np.array([0.2, -0.1, 8.0])
    image = refiner.renderer.render(_wxyz(truth)[None], t[None])[0]
    out = refine(image, scene.tango())
    assert out.converged and out.source == "search"
    assert metrics.rotation_error_deg(_wxyz(truth), out.q) < 1.0 and np.linalg.norm(out.t - t) < 0.05
    with pytest.raises(ValueError, match="give both q0 and t0"):
        refine(image, scene.tango(), q0=[1.0, 0, 0, 0])
