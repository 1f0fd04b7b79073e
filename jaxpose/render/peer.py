"""Another renderer's images of the same poses: pyrender's physically based shading of a mesh file.

Not every pixel of a domain-shift test may come from jaxpose's own shaders: :func:`pyrender_images` renders a
model with pyrender (metallic-roughness materials, its own lights, its own rasterisation), under the
direction and strength of a :class:`~jaxpose.render.Lighting`'s sun and ambient. Its intensity scale is
pyrender's, not jaxpose's (a directional light of ``4 x intensity / 1.5`` lux): the images differ in shading as a
real camera's do, not only in noise. pyrender is an optional dependency (``pip install pyrender``; the ``test``
and ``bench`` extras bring it).
"""

from __future__ import annotations

import numpy as np

from jaxpose._progress import progress_bar
from jaxpose.pose.camera import Camera
from jaxpose.pose.rotations import quat_to_matrix
from jaxpose.render.gl import Lighting

__all__ = ["PeerError", "pyrender_images"]


class PeerError(RuntimeError):
    """The peer renderer cannot run here (not installed) or cannot read the model."""


def _light_pose(toward_sun: np.ndarray) -> np.ndarray:
    """A pyrender node pose whose -z (the direction a directional light shines) points away from the sun."""
    z = toward_sun / np.linalg.norm(toward_sun)
    x = np.cross([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


def _meshes(model):
    """pyrender meshes of a :class:`~jaxpose.render.Model`: the packaged Tango from its OBJ file (with its
    textures, read by trimesh as pyrender's users do), any other model from its parts' triangles (each part's
    albedo as a matte base colour; textures are not carried over)."""
    import pyrender
    import trimesh

    from jaxpose.render import scene as scene_mod

    if model.name == "tango" and model.source in ("tango()", str(scene_mod.TANGO_OBJ)):
        loaded = trimesh.load(scene_mod.TANGO_OBJ, force="scene")
        return [pyrender.Mesh.from_trimesh(g) for g in loaded.geometry.values()]
    out = []
    for part in model.parts:
        corners = part.positions.reshape(-1, 3)
        mesh = trimesh.Trimesh(corners, np.arange(len(corners)).reshape(-1, 3), process=False)
        a = float(part.material.albedo)
        material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[a, a, a, 1.0], roughnessFactor=0.8)
        out.append(pyrender.Mesh.from_trimesh(mesh, material=material, smooth=False))
    return out


def pyrender_images(
    model,
    q: np.ndarray,
    t: np.ndarray,
    camera: Camera,
    lighting: Lighting = Lighting(),
    *,
    progress: bool = False,
) -> np.ndarray:
    """Grayscale uint8 images (N, H, W) of ``model`` (a :class:`~jaxpose.render.Model`) at poses ``q`` (N, 4)
    wxyz, ``t`` (N, 3) m, rendered by pyrender over black space, lit by ``lighting``'s sun (body or camera
    frame) and ambient; grayscale by ITU-R 601 weights of pyrender's colour."""
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # headless, as jaxpose's own renderer (before PyOpenGL loads)
    try:
        import pyrender
    except ImportError as e:
        raise PeerError(f"the peer renderer needs pyrender ({e}): pip install pyrender") from None
    q, t = np.atleast_2d(np.asarray(q, np.float64)), np.atleast_2d(np.asarray(t, np.float64))
    a = lighting.ambient
    scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[a, a, a])
    for mesh in _meshes(model):
        scene.add(mesh)
    sun = np.asarray(lighting.sun, np.float64)
    light = scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=4.0 * lighting.intensity / 1.5))
    # pyrender measures the principal point from the first pixel's corner, jaxpose (as OpenCV) from its centre:
    # without the half pixel its images sit 0.5 px up and left of the pinhole projection
    cam = pyrender.IntrinsicsCamera(camera.fx, camera.fy, camera.cx + 0.5, camera.cy + 0.5, znear=0.05, zfar=1e4)
    node = scene.add(cam, pose=np.eye(4))
    renderer = pyrender.OffscreenRenderer(camera.width, camera.height)
    out = np.empty((len(q), camera.height, camera.width), np.uint8)
    bar = progress_bar(progress, total=len(q), unit="img", desc="pyrender")
    try:
        for i, (r, ti) in enumerate(zip(quat_to_matrix(q), t, strict=True)):  # body to camera, x_C = R x_B + t
            pose = np.eye(4)
            pose[:3, :3] = r.T @ np.diag([1.0, -1.0, -1.0])  # OpenGL's camera looks along -z, y up
            pose[:3, 3] = -r.T @ ti
            scene.set_pose(node, pose)
            scene.set_pose(light, _light_pose(r.T @ sun if lighting.frame == "camera" else sun))
            color, _ = renderer.render(scene)
            out[i] = np.rint(color[..., :3] @ np.array([0.299, 0.587, 0.114])).clip(0, 255).astype(np.uint8)
            bar.update(1)
    finally:
        renderer.delete()
        bar.close()
    return out
