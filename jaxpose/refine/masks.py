"""Masks (H, W) or stacks of them (K, H, W) of bool: boxes, centroids, moments, components and overlaps. Pure numpy
(scipy for the components)."""

from __future__ import annotations

import numpy as np

__all__ = ["box", "centroid", "iou", "largest_component", "moments", "uint8_level"]


def box(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """Rows and columns of a mask's bounding box grown by ``margin`` pixels (the whole image if it is empty)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return slice(0, mask.shape[0]), slice(0, mask.shape[1])
    h, w = mask.shape
    return (
        slice(max(0, rows[0] - margin), min(h, rows[-1] + margin + 1)),
        slice(max(0, cols[0] - margin), min(w, cols[-1] + margin + 1)),
    )


def centroid(mask: np.ndarray) -> np.ndarray:
    """The ``(u, v)`` centroid of a mask's pixels (NaN for an empty mask)."""
    if not mask.any():
        return np.full(2, np.nan)
    vv, uu = np.nonzero(mask)
    return np.array([uu.mean(), vv.mean()])


def largest_component(mask: np.ndarray) -> np.ndarray:
    """The mask's big pieces: every connected piece of at least 5 % of the largest's area (a target may fall apart
    in shadow)."""
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.reshape(-1), minlength=n + 1)
    sizes[0] = 0  # the background
    return (sizes >= 0.05 * sizes.max())[lab]  # the target may fall apart in shadow: keep big pieces


def moments(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas (K,) in pixels and centroids (K, 2) ``(u, v)`` of masks (K, H, W) (NaN for an empty mask)."""
    area = masks.sum(axis=(1, 2)).astype(np.float64)
    u = masks.sum(axis=1) @ np.arange(masks.shape[2], dtype=np.float64)
    v = masks.sum(axis=2) @ np.arange(masks.shape[1], dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return area, np.stack([u, v], axis=1) / area[:, None]


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of masks ``a`` (K, H, W) with ``b`` (H, W)."""
    return np.sum(a & b, axis=(1, 2)) / np.maximum(np.sum(a | b, axis=(1, 2)), 1)


def uint8_level(level: float) -> np.uint8:
    """A foreground level (0..1) on the 0..255 scale of rendered images."""
    return np.uint8(min(255, int(255 * level)))
