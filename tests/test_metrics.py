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
