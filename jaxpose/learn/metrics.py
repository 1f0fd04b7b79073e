"""The paper's metrics: accuracy, one-vs-rest precision / recall / F-measure, E_R, E_T, confidence, availability.

Classification metrics are ``sklearn.metrics``'s: per-class precision, recall and F1
with 0 where a ratio is 0/0, macro averages over the classes present in the true or predicted labels.
``E_R = 2 acos(|z_s|)``, ``z = q_true * conj(q_est)`` (degrees) and ``E_T = ||t_est - t_true||`` (metres).
The paper's confidence is the ratio of the top-1 to the top-2 class probability; "high confidence" is a ratio
above 2, and the availability of a subset is the fraction of images it keeps.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxpose.pose import so3

_angle_between = jax.jit(so3.angle_between)  # one compiled call, not a compile per eager op

__all__ = [
    "accuracy",
    "precision_recall_f1",
    "classification_report",
    "rotation_error_deg",
    "translation_error_m",
    "summary",
    "confidence_ratio",
    "HIGH_CONFIDENCE",
]

#: The paper's threshold on the top-1 / top-2 probability ratio.
HIGH_CONFIDENCE = 2.0


def accuracy(y_true, y_pred) -> float:
    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    if y_true.shape != y_pred.shape or y_true.ndim != 1 or len(y_true) == 0:
        raise ValueError(f"accuracy needs two equal-length 1-d label arrays, got {y_true.shape} and {y_pred.shape}")
    return float(np.mean(y_true == y_pred))


def precision_recall_f1(y_true, y_pred, labels=None) -> dict[str, np.ndarray]:
    """Per-class one-vs-rest precision, recall, F1 and support over ``labels`` (default: the classes present in
    the true or predicted labels), 0 where a ratio is 0/0: ``sklearn.metrics.precision_recall_fscore_support``."""
    from sklearn.metrics import precision_recall_fscore_support

    y_true, y_pred = np.asarray(y_true), np.asarray(y_pred)
    labels = np.union1d(y_true, y_pred) if labels is None else np.asarray(labels)
    p, r, f, support = precision_recall_fscore_support(y_true, y_pred, labels=labels, zero_division=0)
    return {"labels": labels, "precision": p, "recall": r, "f1": f, "support": np.asarray(support, int)}


def classification_report(y_true, y_pred) -> dict[str, float]:
    """Accuracy and the macro averages of precision, recall and F-measure."""
    prf = precision_recall_f1(y_true, y_pred)
    return {
        "accuracy": accuracy(y_true, y_pred),
        "macro_precision": float(prf["precision"].mean()),
        "macro_recall": float(prf["recall"].mean()),
        "macro_f1": float(prf["f1"].mean()),
    }


def rotation_error_deg(q_true, q_est) -> np.ndarray:
    """The paper's E_R in degrees, per image; q and -q give the same error."""
    return np.degrees(np.asarray(_angle_between(np.asarray(q_true), np.asarray(q_est))))


def translation_error_m(t_true, t_est) -> np.ndarray:
    """The paper's E_T in metres, per image."""
    return np.linalg.norm(np.asarray(t_est, dtype=np.float64) - np.asarray(t_true, dtype=np.float64), axis=-1)


def summary(values) -> dict[str, float]:
    """Mean, min, max and (population) standard deviation, as the paper's comparison table reports them."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "min": float("nan"), "max": float("nan"), "std": float("nan"), "count": 0}
    stats = {"mean": v.mean(), "min": v.min(), "max": v.max(), "std": v.std()}
    return {**{k: float(x) for k, x in stats.items()}, "count": int(v.size)}


def confidence_ratio(probs) -> np.ndarray:
    """Top-1 over top-2 class probability per image (``inf`` where the second is 0)."""
    p = np.asarray(probs, dtype=np.float64)
    top = -np.sort(-p, axis=-1)[..., :2]
    with np.errstate(divide="ignore"):
        return top[..., 0] / top[..., 1]
