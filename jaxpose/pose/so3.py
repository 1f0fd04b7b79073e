"""Unit quaternions for 3D rotations: pure ``jnp`` functions over arrays.

Layout is scalar first, ``(w, x, y, z)``, with the Hamilton product, batched
over leading axes (``(*batch, 4)``) and safe under ``jit``, ``vmap`` and
``grad``: where the maths is singular (the axis of a zero rotation, the
``arccos`` of 1, a 180 degree matrix) the double-``where`` trick keeps
gradients finite.

Pose convention (``docs/paper_readings.md``, "Frames"): ``q(R_BC)`` maps body
coordinates into camera coordinates, ``x_C = R_BC x_B + t_BC``, and the camera
frame is the computer-vision one: x right, y down, z along the boresight.

Converters from other layouts say so in their names: :func:`from_xyzw`,
:func:`as_xyzw` (scipy and SPEED-style scalar-last arrays).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "angle_between",
    "as_rotvec",
    "as_xyzw",
    "canonicalize",
    "conjugate",
    "from_axis_angle",
    "from_matrix",
    "from_rotvec",
    "from_xyzw",
    "identity",
    "look_at",
    "mean",
    "multiply",
    "normalize",
    "random_uniform",
    "rotate",
    "to_axis_angle",
    "to_matrix",
]


def _eps(x: Array) -> float:
    """A dtype-dependent small number: about sqrt of the machine epsilon."""
    return float(jnp.finfo(jnp.result_type(x, jnp.float32)).eps) ** 0.5


def _safe_norm(x: Array, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm whose gradient at zero is zero rather than NaN."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    tiny = sq <= jnp.finfo(jnp.result_type(x, jnp.float32)).tiny
    return jnp.where(tiny, 0.0, jnp.sqrt(jnp.where(tiny, 1.0, sq)))


def identity(shape: tuple[int, ...] = (), dtype=None) -> Float[Array, "*batch 4"]:
    """The identity rotation, ``(1, 0, 0, 0)``, broadcast to ``shape``."""
    return jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], dtype=dtype), (*shape, 4))


def normalize(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Scale quaternions to unit norm."""
    q = jnp.asarray(q)
    return q / _safe_norm(q, keepdims=True)


def canonicalize(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Pick the representative with ``w >= 0`` (q and -q are the same rotation)."""
    q = jnp.asarray(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def multiply(p: Float[ArrayLike, "*batch 4"], q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Hamilton product ``p * q`` (apply q first, then p)."""
    p, q = jnp.asarray(p), jnp.asarray(q)
    pw, px, py, pz = jnp.moveaxis(p, -1, 0)
    qw, qx, qy, qz = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Conjugate ``(w, -x, -y, -z)``: the inverse of a unit quaternion."""
    q = jnp.asarray(q)
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def rotate(q: Float[ArrayLike, "*batch 4"], v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Rotate vectors: ``R(q) v`` for unit quaternions."""
    q, v = jnp.asarray(q), jnp.asarray(v)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def to_matrix(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix of a quaternion (normalised first): ``R v == rotate(q, v)``."""
    q = jnp.asarray(q)
    s = 2.0 / jnp.sum(q * q, axis=-1)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def from_matrix(m: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """Quaternion (``w >= 0``) of a rotation matrix, robust for every rotation.

    Shepperd's method: of the four algebraically equal formulas, use the one
    whose square root has the largest argument, so 180 degree rotations
    (``w = 0``) are as accurate as small ones.
    """
    m = jnp.asarray(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    # 4 * (w^2, x^2, y^2, z^2) for the four branches.
    d = jnp.stack([1 + tr, 1 + 2 * m00 - tr, 1 + 2 * m11 - tr, 1 + 2 * m22 - tr], axis=-1)
    best = jnp.argmax(d, axis=-1)
    r = jnp.sqrt(jnp.maximum(jnp.max(d, axis=-1), _eps(m) ** 2))  # 2 |component|
    a21, a12 = m[..., 2, 1], m[..., 1, 2]
    a02, a20 = m[..., 0, 2], m[..., 2, 0]
    a10, a01 = m[..., 1, 0], m[..., 0, 1]
    cand = jnp.stack(
        [
            jnp.stack([r * r, a21 - a12, a02 - a20, a10 - a01], axis=-1),
            jnp.stack([a21 - a12, r * r, a01 + a10, a02 + a20], axis=-1),
            jnp.stack([a02 - a20, a01 + a10, r * r, a12 + a21], axis=-1),
            jnp.stack([a10 - a01, a02 + a20, a12 + a21, r * r], axis=-1),
        ],
        axis=-2,
    )
    q = jnp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :] / (2.0 * r[..., None])
    return canonicalize(normalize(q))


def from_axis_angle(axis: Float[ArrayLike, "*batch 3"], angle: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 4"]:
    """Rotation by ``angle`` radians about ``axis`` (normalised here)."""
    axis, angle = jnp.asarray(axis), jnp.asarray(angle)
    axis = axis / _safe_norm(axis, keepdims=True)
    half = 0.5 * angle[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def to_axis_angle(q: Float[ArrayLike, "*batch 4"]) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch"]]:
    """Axis (unit) and angle in ``[0, pi]`` of a rotation; the axis of the identity is +x."""
    rotvec = as_rotvec(q)
    angle = _safe_norm(rotvec)
    small = angle < _eps(rotvec)
    axis = jnp.where(
        small[..., None],
        jnp.array([1.0, 0.0, 0.0], dtype=rotvec.dtype),
        rotvec / jnp.where(small, 1.0, angle)[..., None],
    )
    return axis, angle


def from_rotvec(v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """Exponential map: the rotation vector ``angle * axis`` to a quaternion."""
    v = jnp.asarray(v)
    theta_sq = jnp.sum(v * v, axis=-1)
    small = theta_sq < _eps(v) ** 2
    safe = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe)
    w = jnp.where(small, 1.0 - theta_sq / 8.0, jnp.cos(0.5 * theta))
    s = jnp.where(small, 0.5 - theta_sq / 48.0, jnp.sin(0.5 * theta) / theta)
    return jnp.concatenate([w[..., None], s[..., None] * v], axis=-1)


def as_rotvec(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """Logarithm map: the rotation vector (angle in ``[0, pi]``) of a quaternion."""
    q = canonicalize(normalize(q))
    w, u = q[..., 0], q[..., 1:]
    n = _safe_norm(u)
    small = n < _eps(q)
    safe_n = jnp.where(small, 1.0, n)
    # angle / sin(angle / 2) with angle = 2 atan2(n, w); series 2/w (1 - n^2 / (3 w^2)) near 0.
    scale = jnp.where(small, 2.0 / w - 2.0 * n * n / (3.0 * w**3), 2.0 * jnp.arctan2(n, w) / safe_n)
    return scale[..., None] * u


def angle_between(q1: Float[ArrayLike, "*batch 4"], q2: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch"]:
    """The paper's E_R, folded: ``2 acos(|z_s|)``, ``z = q1 * conj(q2)``, in radians in ``[0, pi]``.

    The paper writes ``2 acos(z_s)`` without the absolute value, which runs to ``2 pi`` and gives q and -q
    (the same rotation) different errors; jaxpose keeps the folded form, the rotation's angle. Computed as
    ``2 atan2(|z_v|, |z_s|)``, equal to the arccos form but accurate near zero and with finite gradients there.
    """
    z = multiply(normalize(q1), conjugate(normalize(q2)))
    return 2.0 * jnp.arctan2(_safe_norm(z[..., 1:]), jnp.abs(z[..., 0]))


def look_at(position: Float[ArrayLike, "*batch 3"], roll: Float[ArrayLike, "*batch"] = 0.0) -> Float[Array, "*batch 4"]:
    """Attitude ``q(R_BC)`` of a camera at ``position`` (body frame) looking at the origin.

    The boresight z points at the body origin, x is right and y down. The
    reference "down" is body +y, so a camera at ``(0, 0, -r)`` has
    ``R_BC = I`` and ``t_BC = (0, 0, r)``; a camera on the y axis uses body
    +z as its reference instead. ``roll`` (radians) then turns the camera
    about its boresight, from its x axis towards its y axis: a positive roll
    turns the image content counter-clockwise on screen (a point right of
    the image centre moves above it at +90 degrees).
    """
    p = jnp.asarray(position)
    dtype = jnp.result_type(p, jnp.float32)
    p = p.astype(dtype)
    roll = jnp.broadcast_to(jnp.asarray(roll, dtype), p.shape[:-1])
    z = -p / _safe_norm(p, keepdims=True)
    down = jnp.array([0.0, 1.0, 0.0], dtype)
    alt = jnp.array([0.0, 0.0, 1.0], dtype)
    x0 = jnp.cross(down, z)
    degenerate = _safe_norm(x0, keepdims=True) < 1e-6
    x0 = jnp.where(degenerate, jnp.cross(alt, z), x0)
    x0 = x0 / _safe_norm(x0, keepdims=True)
    y0 = jnp.cross(z, x0)
    c, s = jnp.cos(roll)[..., None], jnp.sin(roll)[..., None]
    x = c * x0 + s * y0
    y = -s * x0 + c * y0
    # Rows of R_BC are the camera axes expressed in the body frame.
    r_bc = jnp.stack([x, y, z], axis=-2)
    return from_matrix(r_bc)


def random_uniform(key: jax.Array, shape: tuple[int, ...] = (), dtype=None) -> Float[Array, "*shape 4"]:
    """Rotations drawn uniformly (Haar measure) on SO(3): normalised 4D Gaussians."""
    g = jax.random.normal(key, (*shape, 4)) if dtype is None else jax.random.normal(key, (*shape, 4), dtype)
    return canonicalize(normalize(g))


def mean(
    q: Float[ArrayLike, "*batch k 4"], weights: Float[ArrayLike, "*batch k"] | None = None
) -> Float[Array, "*batch 4"]:
    """Weighted average rotation (Markley et al. 2007): the principal eigenvector of
    ``M = sum_i w_i q_i q_i^T``; insensitive to the sign of each ``q_i``."""
    q = jnp.asarray(q)
    w = jnp.ones(q.shape[:-1], q.dtype) if weights is None else jnp.asarray(weights, q.dtype)
    m = jnp.einsum("...k,...ki,...kj->...ij", w, q, q)
    return canonicalize(_principal_eigenvector(m))


@jax.custom_jvp
def _principal_eigenvector(m: Array) -> Array:
    """Eigenvector of the largest eigenvalue of symmetric ``m`` (``(*batch, d, d)``)."""
    return jnp.linalg.eigh(m)[1][..., :, -1]


@_principal_eigenvector.defjvp
def _principal_eigenvector_jvp(primals, tangents):
    # Only the top eigenpair is differentiated: dv = sum_j v_j (v_j^T dM v) / (lam - lam_j).
    # eigh's own JVP divides by every eigenvalue gap and gives NaN when the
    # other eigenvalues coincide (e.g. all samples equal), which does not
    # affect the top eigenvector.
    (m,), (dm,) = primals, tangents
    lam, vecs = jnp.linalg.eigh(m)
    v = vecs[..., :, -1]
    gap = lam[..., -1:] - lam
    ok = gap > _eps(m) * jnp.maximum(jnp.abs(lam[..., -1:]), 1.0)
    inv_gap = jnp.where(ok, 1.0 / jnp.where(ok, gap, 1.0), 0.0)
    proj = jnp.einsum("...ij,...jk,...k->...i", jnp.swapaxes(vecs, -1, -2), dm, v)
    return v, jnp.einsum("...ij,...j->...i", vecs, inv_gap * proj)


def from_xyzw(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """Scalar-last ``(x, y, z, w)`` (scipy's default) to jaxpose's ``(w, x, y, z)``."""
    return jnp.roll(jnp.asarray(q), 1, axis=-1)


def as_xyzw(q: Float[ArrayLike, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """jaxpose's ``(w, x, y, z)`` to scalar-last ``(x, y, z, w)``."""
    return jnp.roll(jnp.asarray(q), -1, axis=-1)
