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
from jaxtyping import Array, ArrayLike, Float, Int

from jaxpose.pose import so3
from jaxpose.pose.posegrid import PoseGrid

__all__ = ["argmax_pose", "topk_attitude_ids", "topk_attitudes", "topk_mean_pose"]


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


def _attitude_marginals(probs: Array, grid: PoseGrid, k) -> tuple[Array, Array, int]:
    """Each attitude's probability summed over the grid's ranges (*batch, A), its expected range given that
    attitude (*batch, A) and ``k`` checked and clipped to A."""
    _check(probs, grid)
    if not (isinstance(k, int) and 1 <= k):
        raise ValueError(f"k must be a positive integer, got {k!r}")
    a = grid.attitudes_per_range
    per = probs.reshape(*probs.shape[:-1], len(grid.radii), a)  # label = range_index * a + attitude
    p_att = jnp.sum(per, axis=-2)
    radii = jnp.asarray(grid.radii, probs.dtype)
    r_att = jnp.sum(per * radii[:, None], axis=-2) / jnp.maximum(p_att, jnp.finfo(probs.dtype).tiny)
    return p_att, r_att, min(k, a)


def topk_attitudes(
    probs: Float[ArrayLike, "*batch L"], grid: PoseGrid, k: int = 5
) -> tuple[Float[Array, "*batch k 4"], Float[Array, "*batch k"], Float[Array, "*batch k"]]:
    """The ``k`` most probable *attitudes* (probabilities summed over the grid's ranges, so one attitude at two
    ranges is one start, not two), each with its expected range given that attitude, and its probability:
    ``q`` (*batch, k, 4), ``r`` (*batch, k) metres, ``p`` (*batch, k). The starts of a pose refinement."""
    probs = jnp.asarray(probs)
    p_att, r_att, k = _attitude_marginals(probs, grid, k)
    p, idx = jax.lax.top_k(p_att, k)
    q = jnp.asarray(grid.attitudes(), probs.dtype)[idx]
    return q, jnp.take_along_axis(r_att, idx, axis=-1), p


def topk_attitude_ids(probs: Float[ArrayLike, "*batch L"], grid: PoseGrid, k: int = 5) -> Int[Array, "*batch k"]:
    """The attitude indices (*batch, k) of :func:`topk_attitudes`' ``q``, most probable first: row ``i`` of
    ``grid.attitudes()`` is attitude ``i``, whose labels are ``i``, ``i + A``, ... (A attitudes per range)."""
    probs = jnp.asarray(probs)
    p_att, _, k = _attitude_marginals(probs, grid, k)
    return jax.lax.top_k(p_att, k)[1]
