"""Rotations in numpy float64, whatever JAX's precision: for code that runs between JAX calls (the renderer's
matrices, the refiner's bookkeeping) and must not depend on ``jax_enable_x64``.

Quaternions are ``(w, x, y, z)``, Hamilton product, as in :mod:`jaxpose.pose.so3` (the JAX home of SO(3), which
these agree with to float64 rounding; ``tests/test_rotations.py`` checks both against scipy's ``Rotation``).
"""

from __future__ import annotations

from itertools import permutations, product

import numpy as np

__all__ = ["cube_rotations", "matrix_to_quat", "quat_to_matrix", "rotation_between"]


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions ``q`` (..., 4) wxyz (normalised here first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternions (..., 4) wxyz, ``w >= 0``, of rotation matrices ``R`` (..., 3, 3).

    A matrix that is not orthogonal to 1e-12 (a float32 solver's output) is first replaced by the nearest rotation
    (``U V^T`` of its SVD); then Shepperd's method takes the quaternion from the largest of the trace and the
    diagonal, which keeps it accurate near 180 degrees. The same steps as scipy's ``Rotation.from_matrix``."""
    m = np.array(R, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3), got shape {m.shape}")
    if np.any(np.linalg.det(m) <= 0):
        raise ValueError("a rotation matrix has a non-positive determinant (a reflection or a degenerate frame)")
    skewed = ~np.all(np.isclose(m @ np.swapaxes(m, -1, -2), np.eye(3), atol=1e-12), axis=(-2, -1))
    if np.any(skewed):
        u, _, vt = np.linalg.svd(m[skewed], full_matrices=False)
        m[skewed] = u @ vt
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    choice = np.argmax(np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], trace], -1), axis=-1)
    xyzw = np.empty(m.shape[:-2] + (4,))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        at = choice == i
        xyzw[at, i] = 1 - trace[at] + 2 * m[at, i, i]
        xyzw[at, j] = m[at, j, i] + m[at, i, j]
        xyzw[at, k] = m[at, k, i] + m[at, i, k]
        xyzw[at, 3] = m[at, k, j] - m[at, j, k]
    at = choice == 3
    xyzw[at, 0] = m[at, 2, 1] - m[at, 1, 2]
    xyzw[at, 1] = m[at, 0, 2] - m[at, 2, 0]
    xyzw[at, 2] = m[at, 1, 0] - m[at, 0, 1]
    xyzw[at, 3] = 1 + trace[at]
    xyzw /= np.linalg.norm(xyzw, axis=-1, keepdims=True)
    q = xyzw[..., [3, 0, 1, 2]]
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def rotation_between(a, b) -> np.ndarray:
    """Quaternions (K, 4) of the least rotations taking directions ``a`` (K, 3) onto ``b`` (K, 3) (the turn about
    the x axis for opposite directions is one of many)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    angle = np.arctan2(s, np.einsum("ki,ki->k", a, b))
    axis = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], [[1.0, 0.0, 0.0]])
    half = angle / 2
    return np.concatenate([np.cos(half)[:, None], axis * np.sin(half)[:, None]], axis=1)


def cube_rotations() -> np.ndarray:
    """The 23 rotations (23, 4) of the cube's symmetry group other than the identity: the turns by 90 and 180
    degrees about its axes and by 120 about its diagonals, and the half turns about its edges' midlines."""
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0 and not np.allclose(m, np.eye(3)):
                out.append(matrix_to_quat(m))
    return np.array(out)
