"""The paper's metrics of a trained run on a dataset split."""

from __future__ import annotations

from pathlib import Path

from jaxpose.datasets import store
from jaxpose.learn import metrics
from jaxpose.learn.run import load_run
from jaxpose.pose import estimate
from jaxpose.pose.posegrid import PoseGrid

__all__ = ["evaluate", "score_probs"]


def evaluate(out: str | Path, ds: store.Dataset, split: str = "test", k: int = 5) -> dict:
    """The paper's metrics of a run on a split: accuracy, macro F-measure, E_R and E_T of the arg-max pose and
    of the top-``k`` mean pose, confidence and the high-confidence subset."""
    run = load_run(out, ds)
    probs, ids, _ = run.predict(ds, split)
    return score_probs(probs, ids, ds, run.config.level, split, k)


def score_probs(probs, ids, ds: store.Dataset, level: str, split: str = "test", k: int = 5) -> dict:
    """Every metric of class probabilities ``probs`` (N, L) for the images ``ids`` of ``ds`` at ``level``."""
    grid = PoseGrid.preset(level)
    y = ds.labels(level)[ids]
    pred = probs.argmax(1)
    q_true, t_true = ds.poses["q"][ids], ds.poses["t"][ids]
    ratio = metrics.confidence_ratio(probs)
    high = ratio > metrics.HIGH_CONFIDENCE
    result = {"level": level, "split": split, "images": int(len(ids)), **metrics.classification_report(y, pred)}
    for name, (q, t) in (
        ("argmax", estimate.argmax_pose(probs, grid)),
        (f"top{k}", estimate.topk_mean_pose(probs, grid, k)),
    ):
        e_r = metrics.rotation_error_deg(q_true, q)
        e_t = metrics.translation_error_m(t_true, t)
        result[name] = {
            "E_R_deg": metrics.summary(e_r),
            "E_T_m": metrics.summary(e_t),
            "high_confidence": {"E_R_deg": metrics.summary(e_r[high]), "E_T_m": metrics.summary(e_t[high])},
            "per_image": {"E_R_deg": e_r.tolist(), "E_T_m": e_t.tolist()},
        }
    result["confidence"] = {"ratio": ratio.tolist(), "high_fraction": float(high.mean()) if len(high) else 0.0}
    result["ids"] = ids.tolist()
    result["predicted"] = pred.tolist()
    return result
