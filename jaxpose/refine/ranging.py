"""The target's range from its size in the image, before its attitude is known, and the views a classifier is shown.

A classifier trained on a grid's ranges (8 to 12 m on the 3000-label grid) has never seen the target larger or
smaller than it looks there. A flight's images reach nearer and further (6 to 14 m on ``flight-1k``), and what a
label's attitude looks like changes with the size the network sees. The range zoom helps there: the range is
estimated from the target's widest extent in pixels (for a pinhole camera extent ~ f D / range, so
range ~ :func:`extent_constant` / extent, the constant measured on renders of the model at random attitudes),
and the view is zoomed (the focal length scaled) so that the target looks as large as at the nearest of the
grid's ranges. A zoomed view shows the pose at the range ``zoom`` times shorter, which the starts undo.

:func:`view_change` says how an image's view is made (the shift or turn that brings its target onto the centre,
and the zoom); :func:`classifier_view` makes it. ``Run.inputs`` and ``jaxpose eval --refine --view`` use them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxpose.refine.features import CENTRE_BEYOND, _centroid, centred, target_foreground, turned_view, view_turn

__all__ = [
    "CALIBRATION_IMAGES",
    "VIEWS",
    "ViewChange",
    "classifier_view",
    "extent_constant",
    "range_zoom",
    "target_extent",
    "view_change",
]

#: How an off-centre target is brought onto the centre (``shift``: its pixels moved; ``turn``: the camera turned
#: onto it), and with ``+range`` zoomed to the grid's ranges.
VIEWS = ("shift", "turn", "shift+range", "turn+range")
#: Renders behind :func:`extent_constant` (its median moves by about 1 % between seeds at this count).
CALIBRATION_IMAGES = 400
#: Directions over which the widest extent is taken.
EXTENT_DIRECTIONS = 16


def target_extent(image: np.ndarray, mask: np.ndarray | None = None) -> float:
    """The target's widest extent in pixels in one grayscale image: the longest of its foreground's projections
    on 16 directions (NaN when no target is seen). ``mask``: the foreground (:func:`target_foreground`) when
    already known."""
    if mask is None:
        mask = target_foreground(image)
    vv, uu = np.nonzero(mask)
    if len(uu) == 0:
        return float("nan")
    angles = np.linspace(0.0, np.pi, EXTENT_DIRECTIONS, endpoint=False)
    p = np.stack([uu, vv], 1) @ np.stack([np.cos(angles), np.sin(angles)])
    return float((p.max(0) - p.min(0)).max())


def extent_constant(model, camera, radii, *, lighting=None, count: int = CALIBRATION_IMAGES, seed: int = 0) -> float:
    """range x extent (m px), the median over ``count`` renders of ``model`` seen by ``camera`` (with ``lighting``,
    4x MSAA as the datasets are rendered) at uniformly random attitudes on the boresight, at ranges drawn from
    ``radii``: a target's range is about this over its :func:`target_extent`. Only the model and the camera go
    in, no training image and no truth of the images it is used on."""
    from scipy.spatial.transform import Rotation

    from jaxpose.render import Lighting, Renderer

    radii = np.asarray(radii, np.float64).reshape(-1)
    if not (len(radii) and np.all(np.isfinite(radii)) and np.all(radii > 0)):
        raise ValueError(f"radii must be positive ranges in metres, got {radii.tolist()}")
    if not (isinstance(count, int) and count >= 16):
        raise ValueError(f"count must be an integer >= 16, got {count!r}")
    rng = np.random.default_rng(seed)
    q = Rotation.random(count, random_state=rng).as_quat(scalar_first=True)
    r = rng.choice(radii, count)
    t = np.stack([np.zeros(count), np.zeros(count), r], 1)
    with Renderer(model, camera, lighting=Lighting() if lighting is None else lighting, samples=4) as renderer:
        images = renderer.render(q, t)
    values = np.array([target_extent(im) for im in images]) * r
    if not np.any(np.isfinite(values)):
        raise ValueError(f"the model {getattr(model, 'name', model)!r} is not seen in any calibration render")
    return float(np.nanmedian(values))


def range_zoom(extent: float, constant: float, radii) -> float:
    """The zoom (focal length factor) under which a target ``extent`` px wide looks as large as at the nearest of
    ``radii``: its estimated range ``constant / extent`` over that range clipped into ``radii``. 1.0 inside the
    grid's ranges and when no target is seen (NaN extent)."""
    if not (math.isfinite(constant) and constant > 0):
        raise ValueError(f"the extent constant must be a positive number of m px, got {constant!r}")
    if not (math.isfinite(extent) and extent > 0):
        return 1.0
    estimate = constant / extent
    lo, hi = float(min(radii)), float(max(radii))
    return float(estimate / min(max(estimate, lo), hi))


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
            centroid = _centroid(mask)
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
