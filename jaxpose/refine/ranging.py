"""The target's range from its size in the image, before its attitude is known.

A classifier trained on a grid's ranges (8 to 12 m on the 3000-label grid) has never seen the target larger or
smaller than it looks there. A flight's images reach nearer and further (6 to 14 m on ``flight-1k``), and what a
label's attitude looks like changes with the size the network sees. The range zoom helps there: the range is
estimated from the target's widest extent in pixels (for a pinhole camera extent ~ f D / range, so
range ~ :func:`extent_constant` / extent, the constant measured on renders of the model at random attitudes),
and the view is zoomed (the focal length scaled) so that the target looks as large as at the nearest of the
grid's ranges (:func:`jaxpose.refine.views.classifier_view`). A zoomed view shows the pose at the range ``zoom``
times shorter, which the starts undo.
"""

from __future__ import annotations

import math

import numpy as np

from jaxpose.refine.edges import target_foreground

__all__ = ["CALIBRATION_IMAGES", "extent_constant", "range_zoom", "target_extent"]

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
