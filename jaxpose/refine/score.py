"""Render and compare, in pure numpy (no GL: testable on arrays): how well a hypothesis' render explains the image.

The score (0..1) of a clean image is silhouette IoU x (1 - capped chamfer) x the normalised cross-correlation of
render and image (the correlation tells a box's faces apart, which the outline cannot); of a noisy image, where
silhouettes and edges are what the noise blurs, the render's agreement with the image pixel by pixel
(:func:`appearance`). Also the small helpers the strategies rank hypotheses with (:func:`in_view`,
:func:`distinct`).
"""

from __future__ import annotations

import numpy as np

from jaxpose.refine.config import ScoreConfig
from jaxpose.refine.edges import ImageEdges
from jaxpose.refine.masks import box, iou
from jaxpose.refine.sensor import observed

__all__ = ["appearance", "distinct", "geometry", "in_view", "ncc", "score", "unexplained"]


def ncc(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation of images ``a`` (K, H, W) with ``b`` (H, W) over masks ``where`` (K, H, W)."""
    n = np.maximum(where.sum(axis=(1, 2)), 1)
    ma = np.sum(a * where, axis=(1, 2)) / n
    mb = np.sum(b * where, axis=(1, 2)) / n
    da, db = (a - ma[:, None, None]) * where, (b - mb[:, None, None]) * where
    den = np.sqrt(np.sum(da * da, axis=(1, 2)) * np.sum(db * db, axis=(1, 2)))
    return np.where(den > 0, np.sum(da * db, axis=(1, 2)) / np.where(den > 0, den, 1.0), 0.0)


def appearance(
    smooth: np.ndarray, noise: np.ndarray, feats: ImageEdges, scale: float = ScoreConfig.appearance_scale
) -> np.ndarray:
    """How well each hypothesis explains the image, pixel by pixel, as the noisy sensor reads it (0..1):
    exp(-u / ``scale``) (:attr:`ScoreConfig.appearance_scale`), with u the share that :func:`unexplained` gives
    (never clipped to 0: bad hypotheses keep their order, and one of them may be all an image has)."""
    return np.exp(-unexplained(smooth, noise, feats) / scale)


def unexplained(smooth: np.ndarray, noise: np.ndarray, feats: ImageEdges, signed: bool = False) -> np.ndarray:
    """The share of a noisy image that each hypothesis leaves unexplained (K,), 0 for a perfect fit (1 where
    neither image nor render shows anything). ``signed`` keeps a residual below the noise's expected one negative
    (for a search near the optimum, where every pose within the noise would otherwise tie at 0).

    ``smooth`` (K, H, W) are the renders read through :func:`~jaxpose.refine.sensor.observed` and smoothed as the
    image was, ``noise`` (K,) the squared residual a perfect fit would still leave (the smoothed sensor noise,
    summed over the image), ``feats.smooth`` the smoothed image and ``b`` black space's reading. With D the
    squared residual of image and render, S and T the render's and the image's energy above black space (the
    image's less the noise's), the share left unexplained is u = max(D - noise, 0) / (S + T): 0 for a render that
    explains the image down to its noise, 1 - 2 <render, image> / (S + T) (one less an intensity Dice) in
    expectation otherwise. Summed over the whole image, so that every hypothesis of one image is measured on the
    same pixels and the noise's own sum of squares is one constant for all of them: under gaussian-1's noise a
    dim target's silhouette and edges scored a look-alike turned by 180 deg above a fit at the truth (0.39
    against 0.31); its pixels do not."""
    b = float(observed(np.array(0.0), feats.sigma))
    image = feats.smooth
    residual = np.sum((smooth - image) ** 2, axis=(1, 2))
    energy = np.sum((smooth - b) ** 2, axis=(1, 2)) + np.maximum(np.sum((image - b) ** 2) - noise, 0.0)
    excess = residual - noise if signed else np.maximum(residual - noise, 0.0)
    return np.where(energy > 0, excess / np.where(energy > 0, energy, 1.0), 1.0)


def score(
    rendered, feats: ImageEdges, chamfer: np.ndarray, config: ScoreConfig = ScoreConfig()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render and compare: silhouette IoU, the normalised cross-correlation of the smoothed render with the
    smoothed image over both silhouettes, and the score IoU x (1 - capped chamfer) x max(NCC, 0) (without the NCC
    where ``config.shading`` is False); on a noisy
    image the score is :func:`appearance` instead (IoU and NCC are still given). ``rendered``: (foregrounds,
    smoothed renders, noise) (K, H, W), (K, H, W), (K,) as :meth:`~jaxpose.refine.passes.Fitter.views` gives them."""
    from scipy.ndimage import gaussian_filter

    masks, smooth, noise = rendered
    pixels = appearance(smooth, noise, feats, config.appearance_scale) if feats.sigma > 0 else None
    # blurred to the scale of faces (2 px more): which face is bright counts, sub-pixel texture does not. Only
    # the box around every silhouette matters, with a margin wider than the blur's reach
    blur = config.ncc_blur
    rows, cols = box(masks.any(axis=0) | feats.mask, int(4 * blur) + 2)
    masks, smooth, image, mask = (
        masks[:, rows, cols],
        smooth[:, rows, cols],
        feats.smooth[rows, cols],
        feats.mask[rows, cols],
    )
    overlap = iou(masks, mask)
    shading = ncc(gaussian_filter(smooth, (0, blur, blur)), gaussian_filter(image, blur), masks | mask)
    if pixels is not None:
        return overlap, shading, pixels
    fit = geometry(overlap, chamfer)
    return overlap, shading, fit * np.maximum(shading, 0.0) if config.shading else fit


def geometry(overlap, chamfer):
    """The score's geometric part, whatever the lighting: silhouette IoU ``overlap`` x (1 - ``chamfer`` capped to
    0..1), element by element."""
    return overlap * (1.0 - np.clip(chamfer, 0, 1))


def in_view(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Which poses ``q`` (K, 4), ``t`` (K, 3) are finite with the target in front of the camera (K,)."""
    return np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(t), axis=1) & (t[:, 2] > 0)


def distinct(q: np.ndarray, value: np.ndarray, n: int, degrees: float) -> np.ndarray:
    """Indices of up to ``n`` attitudes ``q`` (K, 4) of highest ``value``, each more than ``degrees`` from those
    picked before it (greedy non-maximum suppression; q and -q are one attitude)."""
    cos_half = np.cos(np.deg2rad(degrees) / 2.0)
    picked: list[int] = []
    for i in np.argsort(-np.asarray(value), kind="stable"):
        if picked and np.max(np.abs(q[picked] @ q[i])) > cos_half:
            continue
        picked.append(int(i))
        if len(picked) == n:
            break
    return np.array(picked, int)
