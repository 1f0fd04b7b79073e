"""jaxpose: monocular pose estimation of non-cooperative spacecraft with CNNs, in JAX.

An implementation of Sharma, Beierle & D'Amico, "Pose Estimation for
Non-Cooperative Spacecraft Rendezvous Using Convolutional Neural Networks"
(IEEE Aerospace 2018). The pose-space utilities are plain functions over arrays:

- :mod:`jaxpose.so3`: unit quaternions (w, x, y, z), look-at attitudes, E_R.
- :mod:`jaxpose.sphere`: Thomson-problem camera locations, icospheres.
- :mod:`jaxpose.posegrid`: pose-label grids and Algorithm 1 (label assignment).
- :mod:`jaxpose.camera`: pinhole intrinsics, projection, the matching OpenGL matrices.
- :mod:`jaxpose.scene`: mesh loading and checking, the procedural Tango.
- :mod:`jaxpose.render`: headless moderngl (EGL) rendering, poses in, images out.
- :mod:`jaxpose.sensor`: sensor noise, deterministic per image.
"""

from jaxpose import camera, posegrid, so3, sphere
from jaxpose.camera import PAPER_CAMERA, Camera
from jaxpose.posegrid import PoseGrid, assign_labels

__all__ = ["PAPER_CAMERA", "Camera", "PoseGrid", "assign_labels", "camera", "posegrid", "so3", "sphere"]
__version__ = "0.1.0"
