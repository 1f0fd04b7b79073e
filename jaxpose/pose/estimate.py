"""Class probabilities to a pose estimate: the arg-max label's pose (the paper) and a top-k weighted mean.

A classifier's arg-max pose can never beat its label grid's quantisation floor. Averaging the attitudes of the
``k`` most probable labels, weighted by their probabilities (Markley's quaternion mean, ``so3.mean``), and taking
the probability-weighted range, interpolates between labels and can. Both are reported side by side.

Pure array functions over ``probs`` of shape ``(*batch, L)``: they compose with ``jax.jit`` and ``jax.vmap`` (the
grid is static: its labels are constants of the computation).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from jaxpose.pose import so3
from jaxpose.pose.posegrid import PoseGrid

__all__ = ["argmax_pose", "topk_mean_pose"]


def _check(probs: Array, grid: PoseGrid) -> None:
    if probs.ndim < 1 or probs.shape[-1] != grid.num_labels:
        raise ValueError(f"probs must be (*batch, {grid.num_labels}) for this grid, got {probs.shape}")


def argmax_pose(
    probs: Float[ArrayLike, "*batch L"], grid: PoseGrid
) -> tuple[Float[Array, "*batch 4"], Float[Array, "*batch 3"]]:
    """``q`` (*batch, 4) and ``t`` (*batch, 3) of each image's most probable label (``t = (0, 0, r)``)."""
    probs = jnp.asarray(probs)
    _check(probs, grid)
    lab = grid.labels()
    best = jnp.argmax(probs, axis=-1)
    return jnp.asarray(lab.q)[best], jnp.asarray(lab.t)[best]


def topk_mean_pose(
    probs: Float[ArrayLike, "*batch L"], grid: PoseGrid, k: int = 5
) -> tuple[Float[Array, "*batch 4"], Float[Array, "*batch 3"]]:
    """``q`` (*batch, 4): weighted mean attitude of the top-``k`` labels; ``t`` (*batch, 3) = (0, 0, expected
    range)."""
    probs = jnp.asarray(probs)
    _check(probs, grid)
    if not (isinstance(k, int) and 1 <= k):
        raise ValueError(f"k must be a positive integer, got {k!r}")
    k = min(k, grid.num_labels)
    lab = grid.labels()
    label_q = jnp.asarray(lab.q, probs.dtype)
    label_r = jnp.asarray(lab.radius, probs.dtype)
    p, idx = jax.lax.top_k(probs, k)
    w = p / jnp.sum(p, axis=-1, keepdims=True)
    q = so3.mean(label_q[idx], w)
    r = jnp.sum(w * label_r[idx], axis=-1)
    t = jnp.stack([jnp.zeros_like(r), jnp.zeros_like(r), r], axis=-1)
    return q, t
