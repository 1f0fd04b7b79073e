"""jaxpose: monocular pose estimation of non-cooperative spacecraft with CNNs, in JAX.

An implementation of Sharma, Beierle & D'Amico, "Pose Estimation for
Non-Cooperative Spacecraft Rendezvous Using Convolutional Neural Networks"
(IEEE Aerospace 2018). The pose-space utilities are plain functions over arrays:

- :mod:`jaxpose.so3`: unit quaternions (w, x, y, z), look-at attitudes, E_R.
- :mod:`jaxpose.sphere`: Thomson-problem camera locations, icospheres.
- :mod:`jaxpose.posegrid`: pose-label grids and Algorithm 1 (label assignment).
"""

from jaxpose import posegrid, so3, sphere
from jaxpose.posegrid import PoseGrid, assign_labels

__all__ = ["PoseGrid", "assign_labels", "posegrid", "so3", "sphere"]
__version__ = "0.1.0"
