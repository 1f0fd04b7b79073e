"""Pinhole camera: intrinsics, projection of body points, and the OpenGL matrices that agree with it.

Convention (see ``PAPER_NOTES.md``, "Camera"): computer-vision camera frame (x right, y down, z along the
boresight); pixel ``(u, v)`` has its centre at integer coordinates, ``u`` along columns and ``v`` along rows
counted from the top, as OpenCV has it. OpenGL puts pixel centres at ``i + 0.5``; ``gl_projection`` absorbs the
half-pixel so that a rendered point lands exactly where ``project`` puts it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose import so3

__all__ = ["Camera", "PAPER_CAMERA", "project", "to_camera", "gl_projection", "gl_view"]


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels: focal lengths ``fx, fy``, principal point ``cx, cy`` and the image size."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < 1:
                raise ValueError(f"Camera {name} must be a positive integer number of pixels, got {value!r}")
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"Camera {name} must be finite, got {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Camera focal lengths must be positive, got fx={self.fx!r}, fy={self.fy!r}")

    @classmethod
    def from_fov(cls, width: int = 227, height: int | None = None, fov_deg: float = 31.5) -> Camera:
        """Square pixels, centred principal point ``(size - 1) / 2``; ``fov_deg`` is the horizontal field of view."""
        height = width if height is None else height
        if not (isinstance(fov_deg, int | float) and 0.0 < fov_deg < 180.0):
            raise ValueError(f"field of view must be in (0, 180) degrees, got fov_deg={fov_deg!r}")
        f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """Horizontal and vertical field of view in degrees."""
        return (
            math.degrees(2 * math.atan(self.width / (2 * self.fx))),
            math.degrees(2 * math.atan(self.height / (2 * self.fy))),
        )

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 intrinsic matrix (OpenCV layout)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


#: The paper's camera: 227 x 227 pixels, 31.5 degree field of view (f = 402.4 px).
PAPER_CAMERA = Camera.from_fov(227, 227, 31.5)


def to_camera(
    points: Float[Array, "*batch 3"], q: Float[Array, "*batch 4"], t: Float[Array, "*batch 3"]
) -> Float[Array, "*batch 3"]:
    """Body-frame points into the camera frame: ``x_C = R_BC x_B + t_BC``."""
    return so3.rotate(q, points) + t


def project(
    camera: Camera, points: Float[Array, "*batch 3"], q: Float[Array, "*batch 4"], t: Float[Array, "*batch 3"]
) -> Float[Array, "*batch 2"]:
    """Pixel coordinates ``(u, v)`` of body-frame points seen from pose ``(q, t)``; shapes broadcast."""
    x = to_camera(jnp.asarray(points), jnp.asarray(q), jnp.asarray(t))
    u = camera.fx * x[..., 0] / x[..., 2] + camera.cx
    v = camera.fy * x[..., 1] / x[..., 2] + camera.cy
    return jnp.stack([u, v], axis=-1)


def gl_projection(camera: Camera, near: float, far: float) -> np.ndarray:
    """4 x 4 clip matrix that takes computer-vision camera coordinates straight to OpenGL clip space.

    Column ``u`` lands on window x ``u + 0.5`` and row ``v`` on window y ``v + 0.5``, so reading the framebuffer
    back row by row (bottom first) gives the image top row first with no flip. The y axis is mirrored against
    OpenGL's, which reverses the winding of front faces (the renderer draws both sides). Depth runs from -1 at
    ``near`` to +1 at ``far``.
    """
    if not (0 < near < far):
        raise ValueError(f"need 0 < near < far, got near={near!r}, far={far!r}")
    w, h = camera.width, camera.height
    return np.array(
        [
            [2 * camera.fx / w, 0.0, (2 * camera.cx + 1) / w - 1, 0.0],
            [0.0, 2 * camera.fy / h, (2 * camera.cy + 1) / h - 1, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """``so3.to_matrix`` in numpy float64, whatever JAX's x64 setting (the renderer's bytes must not depend on it)."""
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


def gl_view(q: Float[Array, "*batch 4"], t: Float[Array, "*batch 3"]) -> np.ndarray:
    """4 x 4 (batched) rigid transform from body to camera coordinates, ``[[R_BC, t_BC], [0, 1]]`` (numpy)."""
    r = quat_to_matrix_np(q)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    m = np.zeros((*batch, 4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m
