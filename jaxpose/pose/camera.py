"""Pinhole camera: intrinsics, the projection of body points and its inverse, pixels to rays (jax and numpy only).

Convention (see ``docs/paper_readings.md``, "Frames"): computer-vision camera frame (x right, y down, z along the
boresight); pixel ``(u, v)`` has its centre at integer coordinates, ``u`` along columns and ``v`` along rows
counted from the top, as OpenCV has it. The renderer's OpenGL matrices that agree with it are in
:mod:`jaxpose.render.gl`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxpose.pose import so3

__all__ = ["Camera", "PAPER_CAMERA", "project", "to_camera"]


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

    @property
    def intrinsics(self) -> tuple[float, float, float, float, int, int]:
        """``(fx, fy, cx, cy, width, height)``: a hashable tuple for compiled code that takes the camera as static."""
        return (self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def ray(self, uv) -> np.ndarray:
        """The rays (..., 3) through pixels ``uv`` (..., 2), scaled to a depth (z) of 1: ``((u - cx) / fx,
        (v - cy) / fy, 1)``, numpy float64 (the inverse of :func:`project` up to the depth)."""
        uv = np.asarray(uv, np.float64)
        if uv.shape[-1:] != (2,):
            raise ValueError(f"pixels must be (..., 2) (u, v), got shape {uv.shape}")
        u, v = uv[..., 0], uv[..., 1]
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)

    def unproject(self, uv, depth) -> np.ndarray:
        """Camera-frame points (..., 3) seen at pixels ``uv`` (..., 2) at depths (z, m) ``depth`` (...)."""
        return self.ray(uv) * np.asarray(depth, np.float64)[..., None]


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
