"""The views a classifier is shown of an image: its target brought onto the centre (shifted or the camera turned
onto it) and, with ``+range``, zoomed to the grid's ranges (:mod:`~jaxpose.refine.ranging`).

A classifier trained on boresight-centred images at a grid's ranges reads an off-centre target's offset, and a
size it never saw, as part of the view. :func:`view_change` says how an image's view is made, :func:`classifier_view`
makes it; ``Run.inputs`` and the refinement's driver (:mod:`jaxpose.pipeline`) use them, one rule for both.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxpose.pose.rotations import quat_to_matrix, rotation_between
from jaxpose.refine.edges import target_centroid, target_foreground
from jaxpose.refine.masks import centroid as mask_centroid
from jaxpose.refine.ranging import range_zoom, target_extent

__all__ = [
    "CENTRE_BEYOND",
    "VIEWS",
    "ViewChange",
    "centred",
    "classifier_view",
    "turned_view",
    "view_change",
    "view_turn",
]

#: :func:`centred` moves a target whose centroid lies further than this share of the image's width from its centre
#: (10 px of 227). Boresight-centred training images (clean-3k) put the lit centroid up to 9.6 px off centre (400
#: of them), the attitude's doing: a classifier trained on them reads that offset as part of the view, so a target
#: within it is left where it is.
CENTRE_BEYOND = 10.0 / 227.0


def view_turn(centroid, camera, beyond: float = CENTRE_BEYOND) -> np.ndarray:
    """The turn (w, x, y, z) that :func:`turned_view` applies for a target whose foreground centroid is
    ``centroid`` (u, v): the least rotation taking the boresight onto the centroid's ray, or the identity for a
    target within ``beyond`` (a share of the width) of the centre or none seen (NaN), without resampling."""
    u, v = np.asarray(centroid, np.float64)
    w, h = camera.width, camera.height
    if not (np.isfinite(u) and np.isfinite(v) and math.hypot((w - 1) / 2 - u, (h - 1) / 2 - v) > beyond * w):
        return np.array([1.0, 0.0, 0.0, 0.0])
    return rotation_between(np.array([[0.0, 0.0, 1.0]]), camera.ray(np.array([[u, v]])))[0]


def turned_view(
    image: np.ndarray, camera, *, centroid=None, zoom: float = 1.0, beyond: float = CENTRE_BEYOND
) -> tuple[np.ndarray, np.ndarray]:
    """What the camera would see turned to look at the target, and with its focal length times ``zoom``: the
    image resampled (bilinear, black outside) through the homography of a pure turn, the least one taking the
    boresight onto the ray of the target's foreground centroid. A pinhole camera turned about its centre sees the
    same rays, so this is the view of that camera exactly, up to resampling, where :func:`centred`'s shift is an
    approximation that grows with the off-axis angle. Targets within ``beyond`` (a share of the width) of the
    centre, and images where none is seen, are not turned (only zoomed).

    Returns the view and the turn's quaternion (w, x, y, z; the identity when not turned): a pose ``(q, t)`` seen
    in the view is ``(turn q, turn t)`` in the camera, with the range ``zoom`` times longer (a zoomed-in view shows
    the target nearer than it is)."""
    from scipy import ndimage

    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"turned_view needs one grayscale image (H, W), got shape {img.shape}")
    if not (isinstance(zoom, int | float) and math.isfinite(zoom) and zoom > 0):
        raise ValueError(f"zoom must be a positive factor of the focal length, got {zoom!r}")
    if not (isinstance(beyond, int | float) and beyond >= 0):
        raise ValueError(f"beyond must be a share of the image's width >= 0, got {beyond!r}")
    h, w = img.shape
    if (camera.width, camera.height) != (w, h):
        raise ValueError(f"the camera is {camera.width} x {camera.height} px, the image {w} x {h}")
    turn = view_turn(target_centroid(img) if centroid is None else centroid, camera, beyond)
    if zoom == 1.0 and turn[0] == 1.0:
        return img, turn
    rot = quat_to_matrix(turn[None])[0]
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    fx, fy = camera.fx * zoom, camera.fy * zoom
    rays = np.stack([(uu - camera.cx) / fx, (vv - camera.cy) / fy, np.ones_like(uu)], -1)
    d = rays @ rot.T  # each view pixel's ray in the camera
    ahead = d[..., 2] > 1e-9
    z = np.where(ahead, d[..., 2], 1.0)
    pu = np.where(ahead, camera.fx * d[..., 0] / z + camera.cx, -1e6)
    pv = np.where(ahead, camera.fy * d[..., 1] / z + camera.cy, -1e6)
    src = img.astype(np.float32)
    if zoom < 1.0:  # shrinking: smooth first, so that the samples do not alias
        src = ndimage.gaussian_filter(src, 0.5 * math.sqrt(1.0 / zoom**2 - 1.0))
    out = ndimage.map_coordinates(src, [pv, pu], order=1, mode="constant", cval=0.0)
    if np.issubdtype(img.dtype, np.integer):
        info = np.iinfo(img.dtype)
        out = np.clip(np.rint(out), info.min, info.max)
    return out.astype(img.dtype), turn


def centred(image: np.ndarray, beyond: float = CENTRE_BEYOND, centroid=None) -> tuple[np.ndarray, tuple[int, int]]:
    """The image shifted by whole pixels (black filled in) so that the target's foreground centroid lies on the
    image's centre, when it lies further than ``beyond`` (a share of the width) from it; unchanged otherwise or
    when no target is seen. Returns the image and the shift ``(du, dv)`` in pixels (0, 0 when unchanged).

    What a classifier trained on boresight-centred views is shown of an off-centre target: the view of its
    attitude on the boresight, nearly (a shift stands in for turning the camera by a few degrees). ``centroid``
    ``(u, v)``: the foreground centroid when already known (:func:`image_edges`'s), found here otherwise."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"centred needs one grayscale image (H, W), got shape {img.shape}")
    if not (isinstance(beyond, int | float) and beyond >= 0):
        raise ValueError(f"beyond must be a share of the image's width >= 0, got {beyond!r}")
    if centroid is None:
        centroid = target_centroid(img)
    u, v = np.asarray(centroid, np.float64)
    h, w = img.shape
    du, dv = (w - 1) / 2 - u, (h - 1) / 2 - v
    if not (np.isfinite(du) and np.isfinite(dv)) or math.hypot(du, dv) <= beyond * w:
        return img, (0, 0)
    du, dv = int(round(du)), int(round(dv))
    out = np.zeros_like(img)
    src = img[max(0, -dv) : h - max(0, dv), max(0, -du) : w - max(0, du)]
    out[max(0, dv) : max(0, dv) + src.shape[0], max(0, du) : max(0, du) + src.shape[1]] = src
    return out, (du, dv)


#: How an off-centre target is brought onto the centre (``shift``: its pixels moved; ``turn``: the camera turned
#: onto it), and with ``+range`` zoomed to the grid's ranges.
VIEWS = ("shift", "turn", "shift+range", "turn+range")


@dataclasses.dataclass(frozen=True)
class ViewChange:
    """How one image's classifier view is made from it: a whole-pixel ``shift`` (du, dv) or a ``turn`` (w, x, y, z)
    of the camera (None: that kind of view; the identity or (0, 0) where the target was not moved), then
    ``zoom``, the focal length's factor (1.0 without ``+range``). A pose seen in the view is ``zoom`` times nearer
    than in the camera."""

    view: str
    shift: tuple[int, int] | None
    turn: tuple[float, float, float, float] | None
    zoom: float

    @property
    def moved(self) -> bool:
        """Whether the view differs from the image (a non-zero shift, a turn or a zoom)."""
        return any(self.shift or ()) or (self.turn is not None and self.turn[0] != 1.0) or self.zoom != 1.0


def _check_view(view: str) -> tuple[str, bool]:
    if view not in VIEWS:
        raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {view!r}")
    base, _, ranged = view.partition("+")
    return base, bool(ranged)


def view_change(
    image: np.ndarray,
    camera,
    view: str = "shift",
    *,
    beyond: float = CENTRE_BEYOND,
    constant: float | None = None,
    radii=None,
    centroid=None,
) -> ViewChange:
    """How :func:`classifier_view` makes the ``view`` of ``image``, without resampling it: the target lying further
    than ``beyond`` (a share of the width) off centre is shifted (:func:`jaxpose.refine.centred`) or the camera
    turned onto it (:func:`jaxpose.refine.turned_view`); with ``+range`` the view is then zoomed
    (:func:`range_zoom` of the target's extent with ``constant`` and the grid's ``radii``). ``centroid``: the
    target's foreground centroid when already known."""
    return _change(np.asarray(image), camera, view, beyond, constant, radii, centroid)[0]


def _change(img, camera, view, beyond, constant, radii, centroid) -> tuple[ViewChange, np.ndarray]:
    base, ranged = _check_view(view)
    if ranged and (constant is None or radii is None):
        raise ValueError(f"view {view!r} needs the extent constant and the grid's radii (refine.extent_constant)")
    mask = None
    if centroid is None or ranged:
        mask = target_foreground(img)
        if centroid is None:
            centroid = mask_centroid(mask)
    centroid = np.asarray(centroid, np.float64)
    zoom = range_zoom(target_extent(img, mask), constant, radii) if ranged else 1.0
    if base == "shift":
        du, dv = centred(img, beyond, centroid)[1]
        return ViewChange(view, (int(du), int(dv)), None, zoom), centroid
    turn = view_turn(centroid, camera, beyond)
    return ViewChange(view, None, tuple(float(x) for x in turn), zoom), centroid


def classifier_view(
    image: np.ndarray,
    camera,
    view: str = "shift",
    *,
    beyond: float = CENTRE_BEYOND,
    constant: float | None = None,
    radii=None,
    centroid=None,
) -> tuple[np.ndarray, ViewChange]:
    """The ``view`` of ``image`` a classifier trained on boresight-centred images at the grid's ranges is shown,
    and how it was made (:func:`view_change`, whose arguments these are)."""
    img = np.asarray(image)
    change, centroid = _change(img, camera, view, beyond, constant, radii, centroid)
    if change.shift is not None:
        if any(change.shift):
            img = centred(img, beyond, centroid)[0]
        if change.zoom != 1.0:  # about the principal point, where the shift put the target
            img = turned_view(img, camera, centroid=(camera.cx, camera.cy), zoom=change.zoom, beyond=math.inf)[0]
    elif change.turn[0] != 1.0 or change.zoom != 1.0:
        img = turned_view(img, camera, centroid=centroid, zoom=change.zoom, beyond=beyond)[0]
    return img, change
