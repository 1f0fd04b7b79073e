"""The pose library: SO(3), camera locations on spheres, pose-label grids, estimates, the pinhole camera.

Depends on jax and numpy only (``pip install jaxpose``): importing it loads no renderer, mesh library or
training stack. Every function takes arrays and returns arrays, batched over leading axes, and composes under
``jax.jit``, ``jax.vmap`` and ``jax.grad`` (``tests/test_pose_transforms.py`` runs each through all three).
"""

from jaxpose.pose import camera, estimate, posegrid, so3, sphere
from jaxpose.pose.camera import PAPER_CAMERA, Camera, project
from jaxpose.pose.estimate import argmax_pose, topk_mean_pose
from jaxpose.pose.posegrid import PRESETS, PoseGrid, assign_labels, quantisation_error
from jaxpose.pose.sphere import sphere_points

__all__ = [
    "PAPER_CAMERA",
    "PRESETS",
    "Camera",
    "PoseGrid",
    "argmax_pose",
    "assign_labels",
    "camera",
    "estimate",
    "posegrid",
    "project",
    "quantisation_error",
    "so3",
    "sphere",
    "sphere_points",
    "topk_mean_pose",
]
