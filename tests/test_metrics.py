import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sklearn import metrics as skm

from jaxpose.learn import metrics
from jaxpose.pose import so3
from jaxpose.pose.estimate import argmax_pose, topk_mean_pose
from jaxpose.pose.posegrid import PoseGrid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_classification_metrics_equal_sklearn(seed):
    rng = np.random.default_rng(seed)
    y_true = rng.integers(0, 12, 300)
    y_pred = np.where(rng.random(300) < 0.6, y_true, rng.integers(0, 14, 300))  # some classes never true
    rep = metrics.classification_report(y_true, y_pred)
    assert rep["accuracy"] == pytest.approx(skm.accuracy_score(y_true, y_pred))
    for avg, key in (("macro", "macro_precision"), ("macro", "macro_recall"), ("macro", "macro_f1")):
        fn = {"macro_precision": skm.precision_score, "macro_recall": skm.recall_score, "macro_f1": skm.f1_score}[key]
        assert rep[key] == pytest.approx(fn(y_true, y_pred, average=avg, zero_division=0))
    prf = metrics.precision_recall_f1(y_true, y_pred)
    p, r, f, s = skm.precision_recall_fscore_support(y_true, y_pred, labels=prf["labels"], zero_division=0)
    np.testing.assert_allclose(prf["precision"], p)
    np.testing.assert_allclose(prf["recall"], r)
    np.testing.assert_allclose(prf["f1"], f)
    np.testing.assert_array_equal(prf["support"], s)


def test_f_measure_by_hand():
    """Three classes, counted by hand: class 0 TP 2 FP 1 FN 0, class 1 TP 1 FP 0 FN 1, class 2 TP 0 FP 1 FN 1."""
    y_true, y_pred = [0, 0, 1, 1, 2], [0, 0, 1, 2, 0]
    prf = metrics.precision_recall_f1(y_true, y_pred)
    np.testing.assert_allclose(prf["precision"], [2 / 3, 1.0, 0.0])
    np.testing.assert_allclose(prf["recall"], [1.0, 0.5, 0.0])
    np.testing.assert_allclose(prf["f1"], [0.8, 2 / 3, 0.0])
    assert metrics.classification_report(y_true, y_pred)["macro_f1"] == pytest.approx((0.8 + 2 / 3) / 3)


def test_pose_errors_against_scipy():
    a, b = Rotation.random(50, random_state=0), Rotation.random(50, random_state=1)
    qa, qb = so3.from_xyzw(a.as_quat()), so3.from_xyzw(b.as_quat())
    np.testing.assert_allclose(metrics.rotation_error_deg(qa, -np.asarray(qb)), np.degrees((a * b.inv()).magnitude()))
    t1, t2 = np.random.default_rng(0).normal(size=(2, 50, 3))
    np.testing.assert_allclose(metrics.translation_error_m(t1, t2), np.sqrt(((t1 - t2) ** 2).sum(-1)))
    s = metrics.summary([1.0, 2.0, 6.0])
    assert (s["mean"], s["min"], s["max"], s["std"]) == (3.0, 1.0, 6.0, pytest.approx(np.std([1, 2, 6])))


def test_confidence_ratio():
    p = np.array([[0.6, 0.3, 0.1], [0.4, 0.35, 0.25], [1.0, 0.0, 0.0]])
    r = metrics.confidence_ratio(p)
    np.testing.assert_allclose(r[:2], [2.0, 0.4 / 0.35])
    assert np.isinf(r[2])
    assert list(r > metrics.HIGH_CONFIDENCE) == [False, False, True]


def test_topk_mean_beats_the_argmax_between_labels():
    """An attitude half-way between two neighbouring labels: the two-label mean finds it, the arg-max cannot."""
    grid = PoseGrid((10.0,), 60, 1)
    lab = grid.labels()
    d = np.abs(lab.q @ lab.q.T) - 2 * np.eye(60)
    i, j = np.unravel_index(np.argmax(d), d.shape)  # two neighbouring labels
    truth = np.asarray(so3.mean(np.stack([lab.q[i], lab.q[j]])))
    probs = np.full((1, 60), 1e-6)
    probs[0, i], probs[0, j] = 0.5, 0.49
    q_arg, t_arg = argmax_pose(probs, grid)
    q_mean, t_mean = topk_mean_pose(probs, grid, k=2)
    e_arg = metrics.rotation_error_deg(truth[None], q_arg)[0]
    e_mean = metrics.rotation_error_deg(truth[None], q_mean)[0]
    assert e_mean < 0.1 * e_arg and e_arg > 5
    np.testing.assert_allclose(t_mean, [[0, 0, 10.0]])
    with pytest.raises(ValueError, match="probs must be"):
        argmax_pose(np.ones((1, 5)), grid)


def test_expected_range_interpolates():
    grid = PoseGrid((8.0, 9.0), 6, 1)
    probs = np.zeros((1, 12))
    probs[0, 0], probs[0, 6] = 0.5, 0.5  # same attitude at 8 m and 9 m
    q, t = topk_mean_pose(probs, grid, k=2)
    assert t[0, 2] == pytest.approx(8.5)
    np.testing.assert_allclose(np.abs(q @ grid.labels().q[0]), 1.0, atol=1e-9)


def _about_x(deg):
    return np.array([np.cos(np.radians(deg) / 2), np.sin(np.radians(deg) / 2), 0.0, 0.0])


def test_esa_score_variants_against_hand_computed_vectors():
    """Four images with rotation errors 1, 0.1, 0.3, 0.1 deg and relative translation errors 0.001, 0.003, 0.0001,
    0.0001 (at 10 m): each variant's per-image terms written out by hand."""
    q_true = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
    t_true = np.tile([0.0, 0.0, 10.0], (4, 1))
    q = np.stack([_about_x(1.0), _about_x(0.1), -_about_x(0.3), _about_x(0.1)])  # -q: the same rotation
    t = np.array([[0.01, 0.0, 10.0], [0.0, 0.0, 10.03], [0.0, 0.0, 10.001], [0.0, -0.001, 10.0]])
    r1, r01, r03 = np.radians(1.0), np.radians(0.1), np.radians(0.3)
    expected = {
        "spec2019": [r1 + 0.001, r01 + 0.003, r03 + 0.0001, r01 + 0.0001],
        "spec2021": [r1 + 0.0, 0.0 + 0.003, r03 + 0.0, 0.0 + 0.0],  # each term to 0 below 0.169 deg / 0.002173
        "slab": [r1 + 0.0, 0.0 + 0.0, 0.0 + 0.0, 0.0 + 0.0],  # each term to 0 below 0.5 deg / 0.005
        "joint": [r1 + 0.001, r01 + 0.003, r03 + 0.0001, 0.0],  # 0 only where both are below 0.169 / 0.002173
    }
    for variant, per in expected.items():
        s = metrics.esa_score(q, t, q_true, t_true, variant)
        np.testing.assert_allclose(s["per_image"], per, rtol=1e-6, atol=1e-9, err_msg=variant)
        assert s["score"] == pytest.approx(np.mean(per), rel=1e-6)
        assert s["score"] == pytest.approx(s["rotation"] + s["translation"], rel=1e-9)
    with pytest.raises(ValueError, match="unknown ESA score variant 'spec2020'"):
        metrics.esa_score(q, t, q_true, t_true, "spec2020")
    with pytest.raises(ValueError, match="non-zero"):
        metrics.esa_score(q, t, q_true, np.zeros((4, 3)))


def test_angle_summary_against_numpy():
    v = np.random.default_rng(3).exponential(2.0, size=501)
    s = metrics.angle_summary(v)
    assert s["median"] == pytest.approx(np.median(v)) and s["p90"] == pytest.approx(np.quantile(v, 0.9))
    for d in (1, 2, 5):
        assert s[f"below_{d}"] == pytest.approx(np.count_nonzero(v < d) / len(v))
    assert s["mean"] == pytest.approx(v.mean()) and s["count"] == 501
    assert np.isnan(metrics.angle_summary([])["median"])


def test_topk_attitudes_sum_over_ranges_by_brute_force():
    from jaxpose.pose.estimate import topk_attitude_ids, topk_attitudes

    grid = PoseGrid.preset("3000")
    probs = np.random.default_rng(1).dirichlet(np.full(grid.num_labels, 0.05), size=3)
    q, r, p = (np.asarray(x) for x in topk_attitudes(probs, grid, 4))
    ids = np.asarray(topk_attitude_ids(probs, grid, 4))
    lab = grid.labels()
    a = grid.attitudes_per_range
    for b in range(3):
        mass = np.zeros(a)
        wr = np.zeros(a)
        for label in range(grid.num_labels):  # label by label: the attitude is label % a, the range its radius
            mass[label % a] += probs[b, label]
            wr[label % a] += probs[b, label] * lab.radius[label]
        best = np.argsort(-mass, kind="stable")[:4]
        np.testing.assert_allclose(p[b], mass[best], rtol=1e-9)
        np.testing.assert_allclose(r[b], wr[best] / mass[best], rtol=1e-9)
        np.testing.assert_allclose(q[b], lab.q[best], atol=1e-12)
        np.testing.assert_array_equal(ids[b], best)  # the attitudes' indices, in the same order
    assert q.shape == (3, 4, 4) and r.shape == (3, 4)


def test_a_record_is_resumed_only_from_the_starts_it_was_refined_from():
    """A refinement record matches the run's starts when it holds the same top-k attitudes in the same order and
    the same ranges up to float32 rounding; another k, another order or a range 1 cm off at 10 m does not match,
    and a record whose starts were not recorded (migrated from before records kept them) cannot be checked, so it is
    resumed."""
    from jaxpose.pipeline import same_starts, starts_fields

    a, r = np.array([17, 3, 250]), np.array([9.8, 10.1, 11.4])
    rec = starts_fields(a, r)
    assert same_starts(rec, a, r) and same_starts(rec, a, r.astype(np.float32))
    assert not same_starts(rec, a[:2], r[:2]) and not same_starts(rec, a[::-1], r[::-1])
    assert not same_starts(rec, a, r + np.array([0.0, 0.01, 0.0]))
    assert not same_starts(starts_fields(a, r[:2]), a, r)
    assert same_starts({"id": 4, "start_attitudes": None, "start_ranges": None}, a, r)


def test_start_coverage_counts_starts_within_the_basin_as_scipy_measures_them():
    from jaxpose.pipeline import start_coverage

    rng = np.random.default_rng(3)
    n, k = 40, 6
    truth = Rotation.random(n, random_state=3)
    # each image's starts: the truth turned by angles drawn on either side of 20 deg about random axes
    angles = rng.uniform(0, 60, size=(n, k))
    axes = rng.normal(size=(n, k, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    starts = np.empty((n, k, 4))
    for i in range(n):
        turned = Rotation.from_rotvec(np.radians(angles[i])[:, None] * axes[i]) * truth[i]
        xyzw = turned.as_quat()
        starts[i] = xyzw[:, [3, 0, 1, 2]] * rng.choice([-1.0, 1.0], size=(k, 1))  # q and -q are one attitude
    nearest = np.array(
        [[(Rotation.from_quat(s[[1, 2, 3, 0]]) * truth[i].inv()).magnitude() for s in starts[i]] for i in range(n)]
    )
    got = start_coverage(truth.as_quat()[:, [3, 0, 1, 2]], starts)
    assert got["k"] == k and got["within_deg"] == 20.0
    assert got["top5"] == pytest.approx(np.mean(np.degrees(nearest[:, :5]).min(axis=1) <= 20.0))
    assert got["topk"] == pytest.approx(np.mean(np.degrees(nearest).min(axis=1) <= 20.0))
    assert 0.0 < got["top5"] <= got["topk"] < 1.0  # the draw has images on both sides of the threshold
    with pytest.raises(ValueError, match="q_starts"):
        start_coverage(truth.as_quat(), starts[:, 0])


def test_turned_starts_are_the_attitudes_seen_along_the_pinhole_line_of_sight():
    """A target off the boresight, seen by a camera turned to look at it (the least turn, from scipy's
    align_vectors), has attitude q_virtual there; the start turned onto the ray of the target's pinhole projection
    is its attitude in the real camera. At a corner of the paper's field of view the label attitude misses the
    truth by the off-axis angle (beyond the 20 deg basin), the turned start by nothing."""
    from jaxpose.pipeline import start_coverage, turned_attitudes
    from jaxpose.pose.camera import Camera

    cam = Camera.from_fov(227, fov_deg=31.5)
    rng = np.random.default_rng(5)
    truth = Rotation.random(12, random_state=5)
    q_true, q_virtual, centroids, off_axis = [], [], [], []
    for i in range(12):
        t = np.array([rng.uniform(-1, 1) * 2.9, rng.uniform(-1, 1) * 2.9, 10.0])  # up to 22 deg off axis at 10 m
        los, _ = Rotation.align_vectors([t / np.linalg.norm(t)], [[0.0, 0.0, 1.0]])
        q_true.append(truth[i].as_quat()[[3, 0, 1, 2]])
        q_virtual.append((los.inv() * truth[i]).as_quat()[[3, 0, 1, 2]])
        centroids.append([cam.fx * t[0] / t[2] + cam.cx, cam.fy * t[1] / t[2] + cam.cy])  # pinhole projection
        off_axis.append(np.degrees(los.magnitude()))
    got = np.stack([turned_attitudes(np.array([q]), c, cam)[0] for q, c in zip(q_virtual, centroids)])
    err = [
        np.degrees((Rotation.from_quat(g[[1, 2, 3, 0]]) * Rotation.from_quat(q[[1, 2, 3, 0]]).inv()).magnitude())
        for g, q in zip(got, q_true)
    ]
    np.testing.assert_allclose(err, 0.0, atol=1e-5)
    far = np.array(off_axis) > 20.0
    assert far.any()
    q_true = np.array(q_true)
    assert start_coverage(q_true[far], got[far][:, None])["top5"] == 1.0
    assert start_coverage(q_true[far], np.array(q_virtual)[far][:, None])["top5"] == 0.0
    # no target seen (NaN centroid): the label attitudes come back as they are
    np.testing.assert_array_equal(turned_attitudes(np.array(q_virtual[:1]), [np.nan, np.nan], cam), q_virtual[:1])
