"""Levenberg-Marquardt over SE(3) on point-to-line edge residuals, in pure JAX (jit, vmap over hypotheses).

The pose is ``x_C = R x_B + t``. An increment ``xi = (omega, v)`` turns it about the camera-frame origin of the
body (``R <- Exp(omega) R``, ``t <- t + v``), so rotation and translation stay apart in the normal equations. Each
visible model edge sample ``p`` projects to ``u``; its 2-d normal picks an orientation bin; the nearest image edge
of that orientation, ``e`` with unit normal ``m``, gives the residual ``m . (u - e)`` (pixels). Residuals are
weighted by a Cauchy loss of scale ``s`` (annealed by the caller from coarse to fine), by how well the two
normals agree, and by visibility: a crease counts where one of its faces is turned to the camera, an outline
edge where exactly one is, and a depth render (refreshed by the caller between stages) removes what other parts
hide. The damping is Marquardt's (scaled by the diagonal), so metres and radians need no hand-set scale; a step
is kept only if it lowers the robust cost, with the correspondences looked up again at the new pose.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxpose.refine.edges import BINS

__all__ = ["exp_so3", "residuals", "solve", "solve_many"]


def exp_so3(w: Float[Array, 3]) -> Float[Array, "3 3"]:
    """Rodrigues' formula, exact at ``w = 0`` and smooth near it."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-12
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    k = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=w.dtype)
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def _bin_of(n2d: Array) -> Array:
    ang = jnp.arctan2(n2d[..., 1], n2d[..., 0]) % (2 * jnp.pi)
    return jnp.round(ang / (2 * jnp.pi / BINS)).astype(jnp.int32) % BINS


def residuals(R, t, points, lookup, cam):
    """Residuals (M,), weights (M,), Jacobians (M, 6) and distances to the matched edge (M,) at pose ``(R, t)``.

    ``points`` = ``(P, n0, w0)``: body-frame edge points (M, 3), their image gradient directions (M, 2) where
    they were found and their weights (M,) (0 for padding). ``lookup`` = ``(origin, table)``: a square window's
    (row, column) and, for each direction bin and pixel in it, the nearest edge's sub-pixel ``(u, v)`` and unit
    normal (BINS * S * S, 4) (:meth:`ImageEdges.table`)."""
    return _residuals(R, t, points, _bin_of(points[1]), lookup, cam)


def _residuals(R, t, points, b, lookup, cam):
    """:func:`residuals` with each point's orientation bin ``b`` (M,) given: constant over a solve."""
    P, n0, w0 = points
    origin, table = lookup
    side = int(round((table.shape[0] // BINS) ** 0.5))
    fx, fy, cx, cy, width, height = cam
    # the points turned (before the translation), as elementwise products: XLA's CPU dot is slow on 3 x 3
    rp = P[:, 0:1] * R[:, 0] + P[:, 1:2] * R[:, 1] + P[:, 2:3] * R[:, 2]
    X = rp + t
    z = jnp.maximum(X[:, 2], 1e-6)
    iz = 1.0 / z
    xn, yn = X[:, 0] * iz, X[:, 1] * iz
    u0, u1 = fx * xn + cx, fy * yn + cy
    iu = jnp.clip(jnp.round(u0).astype(jnp.int32) - origin[1], 0, side - 1)
    iv = jnp.clip(jnp.round(u1).astype(jnp.int32) - origin[0], 0, side - 1)
    # one gather of (u, v, m_u, m_v) per point; the indices are in range, and "clip" keeps XLA's gather simple
    edge = jnp.take(table, (b * side + iv) * side + iu, axis=0, mode="clip")
    du0, du1 = u0 - edge[:, 0], u1 - edge[:, 1]
    m0, m1 = edge[:, 2], edge[:, 3]
    r = m0 * du0 + m1 * du1
    dist = jnp.sqrt(du0 * du0 + du1 * du1)
    inside = (u0 >= 0) & (u0 <= width - 1) & (u1 >= 0) & (u1 <= height - 1) & (X[:, 2] > 1e-3)
    w = w0 * inside * jnp.maximum(m0 * n0[:, 0] + m1 * n0[:, 1], 0.0)
    # a = (d u / d X)^T m; d r / d t = a and d r / d omega = (R p) x a
    a = jnp.stack([m0 * fx * iz, m1 * fy * iz, -(m0 * fx * xn + m1 * fy * yn) * iz], axis=-1)
    J = jnp.concatenate([jnp.cross(rp, a), a], axis=-1)
    return r, w, J, dist


def _cost(r, w, s):
    return jnp.sum(w * jnp.log1p((r / s) ** 2)) * (0.5 * s * s)


def solve(R0, t0, points, lookup, cam, scale, iterations: int):
    """``iterations`` LM steps from ``(R0, t0)`` at Cauchy scale ``scale`` (px): one hypothesis.

    Returns the pose, its robust cost per unit weight, the weighted share of inliers (within 1 px of their edge),
    the weight sum, the capped chamfer distance (mean of min(distance, 3 px) / 3 px) and the size of the last
    accepted step (radians plus metres over range)."""

    b = _bin_of(points[1])

    def body(_, state):
        R, t, lam, _, _, r, w, J, dist = state
        rw = w / (1.0 + (r / scale) ** 2)
        H = (J * rw[:, None]).T @ J  # J^T W J
        g = (rw * r) @ J
        cost = _cost(r, w, scale)
        diag = jnp.diag(H)
        A = H + lam * jnp.diag(diag + 1e-9 * (jnp.max(diag) + 1.0))
        step = -jnp.linalg.solve(A, g)
        step = jnp.where(jnp.all(jnp.isfinite(step)), step, jnp.zeros_like(step))
        R1 = exp_so3(step[:3]) @ R
        t1 = t + step[3:]
        # the candidate's whole linearisation: if the step is kept, the next iteration starts from it
        r1, w1, J1, dist1 = _residuals(R1, t1, points, b, lookup, cam)
        better = _cost(r1, w, scale) < cost
        size = jnp.linalg.norm(step[:3]) + jnp.linalg.norm(step[3:]) / jnp.maximum(jnp.linalg.norm(t), 1e-6)
        lam = jnp.where(better, jnp.maximum(lam / 3.0, 1e-6), jnp.minimum(lam * 4.0, 1e6))
        R, t, r, w, J, dist = jax.tree.map(
            lambda new, old: jnp.where(better, new, old), (R1, t1, r1, w1, J1, dist1), (R, t, r, w, J, dist)
        )
        return R, t, lam, jnp.where(better, size, 0.0), better, r, w, J, dist

    dtype = t0.dtype
    lin = _residuals(R0, t0, points, b, lookup, cam)
    state = (R0, t0, jnp.asarray(1e-2, dtype), jnp.asarray(0.0, dtype), jnp.asarray(False), *lin)
    R, t, _, last, _, r, w, _, dist = jax.lax.fori_loop(0, iterations, body, state)
    total = jnp.sum(w)
    inlier = jnp.sum(w * ((jnp.abs(r) < 1.0) & (dist < 2.0))) / jnp.maximum(total, 1e-9)
    chamfer = jnp.sum(w * jnp.minimum(jnp.abs(r), 3.0)) / jnp.maximum(total, 1e-9) / 3.0
    return R, t, _cost(r, w, scale) / jnp.maximum(total, 1e-9), inlier, total, chamfer, last


#: ``solve`` over hypotheses ``R0`` (K, 3, 3), ``t0`` (K, 3), points (K, M, ...), compiled once per shape and stage.
def _solve_many(R0, t0, points, lookup, cam, scale, iterations: int):
    return jax.vmap(lambda R, t, p: solve(R, t, p, lookup, cam, scale, iterations))(R0, t0, points)


solve_many = jax.jit(_solve_many, static_argnames=("cam", "iterations"))
