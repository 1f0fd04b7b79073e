"""Rendering: models (any mesh file, or the procedural Tango shipped as package data), the headless moderngl
renderer (EGL: Mesa's llvmpipe on a CPU, the NVIDIA driver on a GPU), a process pool, and sensor effects.

Install with ``pip install 'jaxpose[render]'`` (moderngl, trimesh, Pillow, scipy, scikit-image).
"""

from jaxpose.render import scene, sensor
from jaxpose.render.gl import DEFAULT_SUN, Lighting
from jaxpose.render.pool import RenderPool, RenderPoolError, render_many
from jaxpose.render.renderer import Renderer, RenderError, render
from jaxpose.render.scene import Model, SceneError

__all__ = [
    "DEFAULT_SUN",
    "Lighting",
    "Model",
    "RenderError",
    "RenderPool",
    "RenderPoolError",
    "Renderer",
    "SceneError",
    "render",
    "render_many",
    "scene",
    "sensor",
]
