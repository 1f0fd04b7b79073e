"""Everything between a pose and the renderer's uniforms, in plain numpy (testable without OpenGL).

The lighting (:class:`Lighting`), the clip matrix that takes computer-vision camera coordinates to OpenGL clip
space (:func:`gl_projection`: column ``u`` lands on window x ``u + 0.5``, so a rendered point falls exactly where
:func:`jaxpose.pose.camera.project` puts it, and reading the framebuffer back bottom row first gives the image
top row first), the body-to-camera transform (:func:`gl_view`), the sun's orthographic shadow view
(:func:`light_matrix`) and the per-image uniforms of a batch of poses (:func:`frame_uniforms`).
Computed in float64 whatever JAX's x64 setting, so the renderer's bytes never depend on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxpose.pose.camera import Camera
from jaxpose.pose.rotations import quat_to_matrix

__all__ = [
    "DEFAULT_SUN",
    "FrameUniforms",
    "Lighting",
    "frame_uniforms",
    "gl_projection",
    "gl_view",
    "light_matrix",
]

#: Direction toward the sun in the Tango body frame: above the solar panel (+z), from the side.
DEFAULT_SUN = (0.45, -0.35, 0.82)


@dataclass(frozen=True)
class Lighting:
    """Illumination: a sun (unit direction toward it, ``frame`` "body" or "camera"), ambient and Earth fill.

    ``fill`` is a dim shadowless directional light from ``fill_direction`` (same frame as the sun), standing
    in for Earth albedo; ``ambient`` lights every surface evenly. Defaults are the paper's "coarse knowledge of
    the illumination": one sun, faint ambient, no fill.
    """

    sun: tuple[float, float, float] = DEFAULT_SUN
    frame: str = "body"
    intensity: float = 1.5
    ambient: float = 0.08
    fill: float = 0.0
    fill_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    shadows: bool = True

    def __post_init__(self):
        if self.frame not in ("body", "camera"):
            raise ValueError(f"Lighting frame must be 'body' or 'camera', got {self.frame!r}")
        for name in ("sun", "fill_direction"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
                raise ValueError(f"Lighting {name} must be a finite non-zero 3-vector, got {getattr(self, name)!r}")
        for name in ("intensity", "ambient", "fill"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Lighting {name} must be finite and >= 0, got {v!r}")


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def light_matrix(sun: np.ndarray, radius: float) -> np.ndarray:
    """Orthographic 4 x 4 view-projection looking along -sun at the body origin, covering the radius."""
    z = -_unit(sun)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _unit(np.cross(helper, z))
    y = np.cross(z, x)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = x / radius, y / radius, z / radius
    return m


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


def gl_view(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(*batch, 4, 4)`` rigid transforms body to camera, ``[[R, t], [0, 1]]``, of q (*batch, 4), t (*batch, 3)."""
    r = quat_to_matrix(q)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    m = np.zeros((*batch, 4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


@dataclass(frozen=True)
class FrameUniforms:
    """Per-image uniforms of a batch of ``N`` poses: what the shaders need, and nothing of OpenGL."""

    mvp: np.ndarray  # (N, 4, 4) float32, column-major (transposed) as GL reads it
    eye: np.ndarray  # (N, 3) float32 camera centre in the body frame, -R^T t
    sun_body: np.ndarray  # (N, 3) float64 unit vector toward the sun, body frame
    fill_body: np.ndarray  # (N, 3) float64 unit vector toward the fill light, body frame


def frame_uniforms(
    camera: Camera,
    q: np.ndarray,
    t: np.ndarray,
    radius: float,
    lighting: Lighting,
    sun: np.ndarray | None = None,
    fill: np.ndarray | None = None,
) -> FrameUniforms:
    """Uniforms of poses ``q`` (N, 4) wxyz, ``t`` (N, 3) m for a model of bounding ``radius`` (m).

    Near and far planes hug the model (``|t| -+ 1.05 radius``) for the best depth precision; ``sun`` and ``fill``
    override the lighting's sun and fill directions, one (3,) or per image (N, 3), in the lighting's frame."""
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    n = len(q)
    view = gl_view(q, t)
    rot = view[:, :3, :3]
    eye = -np.einsum("nji,nj->ni", rot, t)  # camera centre in the body frame: -R^T t
    sun_in = np.broadcast_to(_unit(lighting.sun if sun is None else sun), (n, 3))
    fill_in = np.broadcast_to(_unit(lighting.fill_direction if fill is None else fill), (n, 3))
    if lighting.frame == "camera":
        sun_body = np.einsum("nji,nj->ni", rot, sun_in)
        fill_body = np.einsum("nji,nj->ni", rot, fill_in)
    else:
        sun_body, fill_body = np.asarray(sun_in), np.asarray(fill_in)
    dist = np.linalg.norm(t, axis=1)
    near = np.maximum(dist - 1.05 * radius, 1e-3 * np.maximum(dist, 1.0))
    far = dist + 1.05 * radius
    proj = np.stack([gl_projection(camera, a, b) for a, b in zip(near, far, strict=True)])
    mvp = np.ascontiguousarray(np.transpose(proj @ view, (0, 2, 1)), dtype=np.float32)
    return FrameUniforms(mvp, eye.astype(np.float32), sun_body, fill_body)
