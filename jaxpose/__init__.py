"""jaxpose: monocular pose estimation of non-cooperative spacecraft with CNNs, in JAX.

An implementation of Sharma, Beierle & D'Amico, "Pose Estimation for Non-Cooperative Spacecraft Rendezvous
Using Convolutional Neural Networks" (IEEE Aerospace 2018), in five layers, each an install extra
(``docs/architecture.md``):

- :mod:`jaxpose.pose` (``pip install jaxpose``): SO(3), Thomson camera locations, pose-label grids and
  Algorithm 1, pose estimates, the pinhole camera. jax and numpy only.
- :mod:`jaxpose.render` (``[render]``): meshes and the procedural Tango, the headless moderngl renderer, sensors.
- :mod:`jaxpose.datasets` (``[render]``): the paper's recipes, the on-disk store, SPEED exchange, trajectories.
- :mod:`jaxpose.learn` (``[learn]``): trunks, the feature cache, heads, training, evaluation, metrics.
- :mod:`jaxpose.paper` (``[paper]``): the eight networks, ``jaxpose reproduce``, its report and figures.

Importing :mod:`jaxpose` loads the pose layer only.
"""

from jaxpose.pose import camera, estimate, posegrid, so3, sphere
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.pose.posegrid import PoseGrid, assign_labels

__all__ = [
    "PAPER_CAMERA",
    "Camera",
    "PoseGrid",
    "assign_labels",
    "camera",
    "estimate",
    "posegrid",
    "so3",
    "sphere",
]
__version__ = "0.2.0"
