"""Class probabilities to a pose estimate: the arg-max label's pose (the paper) and a top-k weighted mean.

A classifier's arg-max pose can never beat its label grid's quantisation floor. Averaging the attitudes of the
``k`` most probable labels, weighted by their probabilities (Markley's quaternion mean, ``so3.mean``), and taking
the probability-weighted range, interpolates between labels and can. Both are reported side by side.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxpose import so3
from jaxpose.posegrid import PoseGrid

__all__ = ["argmax_pose", "topk_mean_pose"]


def _grid_arrays(grid: PoseGrid):
    lab = grid.labels()
    return jnp.asarray(lab.q), jnp.asarray(lab.radius)


def argmax_pose(probs, grid: PoseGrid) -> tuple[np.ndarray, np.ndarray]:
    """``q`` (N, 4) and ``t`` (N, 3) of each image's most probable label (``t = (0, 0, r)``)."""
    probs = np.asarray(probs)
    if probs.ndim != 2 or probs.shape[1] != grid.num_labels:
        raise ValueError(f"probs must be (N, {grid.num_labels}) for this grid, got {probs.shape}")
    lab = grid.labels()
    best = probs.argmax(axis=1)
    return lab.q[best], lab.t[best]


@jax.jit
def _topk_mean(probs, label_q, label_r, k_mask):
    p, idx = jax.lax.top_k(probs, k_mask.shape[0])
    w = p * k_mask
    w = w / jnp.sum(w, axis=-1, keepdims=True)
    q = so3.mean(label_q[idx], w)
    r = jnp.sum(w * label_r[idx], axis=-1)
    return q, r


def topk_mean_pose(probs, grid: PoseGrid, k: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """``q`` (N, 4): weighted mean attitude of the top-``k`` labels; ``t`` (N, 3) = (0, 0, expected range)."""
    probs = np.asarray(probs)
    if probs.ndim != 2 or probs.shape[1] != grid.num_labels:
        raise ValueError(f"probs must be (N, {grid.num_labels}) for this grid, got {probs.shape}")
    if not (isinstance(k, int) and 1 <= k):
        raise ValueError(f"k must be a positive integer, got {k!r}")
    k = min(k, grid.num_labels)
    label_q, label_r = _grid_arrays(grid)
    q, r = _topk_mean(jnp.asarray(probs, label_q.dtype), label_q, label_r, jnp.ones(k, label_q.dtype))
    t = np.zeros((len(probs), 3))
    t[:, 2] = np.asarray(r)
    return np.asarray(q), t
