"""The paper's metrics: accuracy, one-vs-rest precision / recall / F-measure, E_R, E_T, confidence, availability.

Classification metrics are ``sklearn.metrics``'s: per-class precision, recall and F1
with 0 where a ratio is 0/0, macro averages over the classes present in the true or predicted labels.
``E_R = 2 acos(|z_s|)``, ``z = q_true * conj(q_est)`` (degrees; the absolute value folds q and -q, so E_R runs
from 0 to 180 degrees) and ``E_T = ||t_est - t_true||`` (metres). ``esa_score`` is the pose score of ESA's
satellite pose estimation challenges, in the variants that code in use computes (see its docstring). The paper's
confidence is the ratio of the top-1 to the top-2 class probability; "high confidence" is a ratio above 2, and
the availability of a subset is the fraction of images it keeps.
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
    "angle_summary",
    "esa_score",
    "ESA_VARIANTS",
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
    """The paper's E_R in degrees, per image, folded to 0..180 deg (:func:`jaxpose.pose.so3.angle_between`): q and -q
    give the same error, where the paper's unfolded ``2 acos(z_s)`` would not."""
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


def angle_summary(errors_deg) -> dict[str, float]:
    """:func:`summary` of rotation errors plus the median, the 90th percentile and the shares below 1, 2, 5 deg."""
    v = np.asarray(errors_deg, dtype=np.float64)
    out = summary(v)
    if v.size == 0:
        return {**out, "median": float("nan"), "p90": float("nan"), "below_1": 0.0, "below_2": 0.0, "below_5": 0.0}
    extra = {"median": np.median(v), "p90": np.percentile(v, 90)}
    extra.update({f"below_{d}": np.mean(v < d) for d in (1, 2, 5)})
    return {**out, **{k: float(x) for k, x in extra.items()}}


#: Thresholds (rotation in degrees, relative translation) below which a term counts as 0, per variant; ``None``
#: for none. ``spec2021``: the 2021 challenge (SPEED+), whose thresholds are the calibration accuracy of its
#: laboratory images; ``slab``: the looser ones of Stanford's SLAB code (0.5 deg, 0.5 %); ``joint``: the 2021
#: thresholds, applied to the image's whole score only when both terms are below them.
ESA_VARIANTS = {
    "spec2019": None,
    "spec2021": (0.169, 0.002173),
    "slab": (0.5, 0.005),
    "joint": (0.169, 0.002173),
}


def esa_score(q, t, q_true, t_true, variant: str = "spec2019") -> dict:
    """ESA's pose score: per image ``E_R`` in radians plus ``|t - t_true| / |t_true|``, averaged over images.

    ``spec2019`` (SPEC2019, the SPEED challenge) adds the two terms as they are. ``spec2021`` and ``slab`` set each
    term to 0 below its threshold (:data:`ESA_VARIANTS`); ``joint`` sets the image's score to 0 only when both
    are below. Returns the mean ``score``, the mean terms ``rotation`` and ``translation`` (after thresholds), and
    the per-image ``per_image`` scores. q: (N, 4) wxyz, t: (N, 3) m; q and -q score the same."""
    if variant not in ESA_VARIANTS:
        raise ValueError(f"unknown ESA score variant {variant!r}; choose one of {', '.join(ESA_VARIANTS)}")
    t_true = np.asarray(t_true, dtype=np.float64)
    norm = np.linalg.norm(t_true, axis=-1)
    if np.any(~(norm > 0)):
        raise ValueError("esa_score: every true translation must be non-zero (the translation term divides by it)")
    e_q = np.radians(rotation_error_deg(q_true, q))
    e_t = translation_error_m(t_true, t) / norm
    limits = ESA_VARIANTS[variant]
    if limits is not None:
        small_q, small_t = np.degrees(e_q) < limits[0], e_t < limits[1]
        if variant == "joint":
            both = small_q & small_t
            e_q, e_t = np.where(both, 0.0, e_q), np.where(both, 0.0, e_t)
        else:
            e_q, e_t = np.where(small_q, 0.0, e_q), np.where(small_t, 0.0, e_t)
    per = e_q + e_t
    return {
        "variant": variant,
        "score": float(per.mean()) if per.size else float("nan"),
        "rotation": float(e_q.mean()) if per.size else float("nan"),
        "translation": float(e_t.mean()) if per.size else float("nan"),
        "per_image": per.tolist(),
    }


def confidence_ratio(probs) -> np.ndarray:
    """Top-1 over top-2 class probability per image (``inf`` where the second is 0)."""
    p = np.asarray(probs, dtype=np.float64)
    top = -np.sort(-p, axis=-1)[..., :2]
    with np.errstate(divide="ignore"):
        return top[..., 0] / top[..., 1]
