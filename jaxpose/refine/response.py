"""A camera's response, estimated as a nuisance of the fit: the image reads ``scale x render ** gamma``.

A camera is not the renderer: its exposure and its response curve (a gamma) brighten or darken the target's faces
unevenly, and a refiner that compares its renders with the pixels as they are then prefers a pose whose shading
happens to match the curve (on the mild camera's images the answers walked from 10 deg starts to a mean of 95
deg). :func:`fit_response` fits the two numbers to the image at one pose (the starts' best fit): over the pixels
around both silhouettes, the image's smoothed intensity above black space against the render's, smoothed alike,
for each gamma of a geometric grid with the scale in closed form (least squares), the least residual winning.
:class:`Response` reads a uint8 render through the curve, a look-up table over the 256 levels, so that every
render of the refinement (its edges, foreground and score) is what the camera would have made of it. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxpose.refine.config import ResponseConfig

__all__ = ["Response", "fit_response"]


@dataclass(frozen=True)
class Response:
    """The image reads ``min(scale x r ** gamma, 1)`` where the renderer draws intensity ``r`` (0..1)."""

    scale: float = 1.0
    gamma: float = 1.0

    def __post_init__(self):
        for name in ("scale", "gamma"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"Response.{name} must be a finite number > 0, got {value!r}")

    def table(self) -> np.ndarray:
        """The curve over the renderer's 256 levels, as the 8-bit levels the camera would record (256,) uint8."""
        levels = np.arange(256) / 255.0
        return np.rint(255.0 * np.clip(self.scale * levels**self.gamma, 0.0, 1.0)).astype(np.uint8)

    def apply(self, images: np.ndarray) -> np.ndarray:
        """uint8 renders (..., H, W) read through the curve (the same shape, uint8)."""
        images = np.asarray(images)
        if images.dtype != np.uint8:
            raise ValueError(f"Response.apply reads uint8 renders, got {images.dtype}")
        return self.table()[images]

    def near_identity(self, tolerance: float) -> bool:
        """Whether gamma and scale both lie within a factor ``1 + tolerance`` of 1."""
        return all(abs(math.log(v)) <= math.log1p(tolerance) for v in (self.scale, self.gamma))


def fit_response(
    image: np.ndarray, render: np.ndarray, black: float = 0.0, config: ResponseConfig = ResponseConfig()
) -> tuple[Response, float]:
    """The response that best explains ``image`` (H, W) 0..1, smoothed, whose black space reads ``black``, by
    ``render`` (H, W) 0..1, smoothed alike, at one pose: ``image - black = scale x render ** gamma`` in least
    squares over the pixels within 3 px of where either shows the target, for each gamma of ``config``'s grid.
    Returns it and the share of the identity's residual it leaves (1 where nothing shows)."""
    from scipy.ndimage import binary_dilation

    y = np.asarray(image, np.float64) - black
    x = np.clip(np.asarray(render, np.float64), 0.0, 1.0)
    if y.shape != x.shape or y.ndim != 2:
        raise ValueError(f"fit_response needs an image and a render of one shape (H, W), got {y.shape}, {x.shape}")
    where = binary_dilation((x > 0.02) | (y > 0.04), iterations=3)
    x, y = x[where], y[where]
    identity = float(np.sum((x - y) ** 2))
    if x.size == 0 or not identity > 0 or not np.any(x > 0):
        return Response(), 1.0
    best = (identity, 1.0, 1.0)
    lo, hi = config.gamma
    for gamma in np.geomspace(lo, hi, config.steps):
        p = x**gamma
        scale = float(p @ y) / float(p @ p)
        if not scale > 0:
            continue
        residual = float(np.sum((np.minimum(scale * p, 1.0) - y) ** 2))
        if residual < best[0]:
            best = (residual, scale, float(gamma))
    return Response(best[1], best[2]), best[0] / identity
