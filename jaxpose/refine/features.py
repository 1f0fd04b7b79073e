"""What the refinement matches: edge samples of the model (from its mesh) and sub-pixel edges of the image.

Model side (:func:`model_edges`, numpy, once per model): every mesh edge whose two faces meet at an angle is
sampled every ``spacing`` metres. A *crease* (faces at ``crease_deg`` or more, the box edges) can show in the image
whenever one of its faces is turned to the camera; a *smooth* edge (a facet of a rod) or a *boundary* edge (one
face) only where it lies on the outline, that is where one face is turned to the camera and the other away.

Image side (:func:`image_edges`, numpy and scipy): the image is smoothed (more when it is noisy: the noise is
measured, not given), its gradient's ridges are kept (non-maximum suppression), each ridge pixel is moved to
its sub-pixel peak along the gradient, and for each of ``BINS`` edge orientations a nearest-edge map says, for
every pixel, where the nearest edge of roughly that orientation lies and which way it faces. The solver then
matches a projected model point to the edge line nearest it with a compatible orientation (point-to-line), a
lookup of constant cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BINS", "ImageEdges", "Ridges", "image_edges", "foreground", "noise_sigma", "ridges", "smoothing_for"]

#: Direction bins of the nearest-edge maps (gradient directions over 360 degrees, so an edge's polarity, dark to
#: bright, counts; each edge goes in the two bins nearest its direction).
BINS = 8
#: Pixels around the target's box where the nearest-edge maps are filled.
MARGIN = 24
#: Sides of the square windows the solver's look-up tables come in (fixed sizes: one compilation each).
WINDOWS = (64, 96, 128, 192, 256)
#: A pixel with no edge of a bin's orientation anywhere maps to this far-away point.
FAR = 1.0e4


@dataclass(frozen=True, eq=False)
class ImageEdges:
    """One image's edges, ready for the solver's lookups.

    ``point`` (BINS, H, W, 2): for each pixel, the sub-pixel ``(u, v)`` of the nearest edge pixel of that bin's
    orientation; ``normal`` (BINS, H, W, 2) its unit gradient direction; ``distance`` (BINS, H, W) pixels to it.
    ``mask`` (H, W) is the target's foreground, ``centroid`` ``(u, v)`` its centre (NaN when no target is
    seen), ``sigma`` the measured noise (0..1 units), ``count`` the number of edge pixels and ``smoothing`` the
    Gaussian's width (px) they were found with (renders of hypotheses are smoothed alike).
    """

    point: np.ndarray
    normal: np.ndarray
    distance: np.ndarray
    mask: np.ndarray
    centroid: np.ndarray
    sigma: float
    count: int
    smoothing: float = 0.7
    box: tuple[int, int, int, int] | None = None  # rows and columns (start, stop) where the maps are filled
    smooth: np.ndarray | None = None  # the smoothed image (0..1) the edges were found in

    def table(self) -> tuple[np.ndarray, np.ndarray]:
        """The solver's look-up table: ``origin`` (2,) int32, the (row, column) of a square window of side
        ``S`` (the smallest of :data:`WINDOWS` that holds the target's box), and ``table`` (BINS * S * S, 4):
        for each bin and pixel of the window, the nearest edge's ``(u, v)`` and unit normal in one row (one gather
        per point, from memory small enough to stay in cache). Outside the window the solver clamps to its rim."""
        _, h, w, _ = self.point.shape
        r_lo, r_hi, c_lo, c_hi = self.box if self.box is not None else (0, h, 0, w)
        need = max(r_hi - r_lo, c_hi - c_lo)
        size = next((s for s in WINDOWS if s >= need), max(h, w))
        origin = []
        for lo, hi, full in ((r_lo, r_hi, h), (c_lo, c_hi, w)):
            start = (lo + hi) // 2 - size // 2
            origin.append(max(0, min(start, full - size)) if size <= full else 0)
        r0, c0 = origin
        out = np.zeros((BINS, size, size, 4), np.float32)
        out[..., :2] = FAR
        rows, cols = slice(r0, min(h, r0 + size)), slice(c0, min(w, c0 + size))
        nr, nc = rows.stop - rows.start, cols.stop - cols.start
        out[:, :nr, :nc, :2] = self.point[:, rows, cols]
        out[:, :nr, :nc, 2:] = self.normal[:, rows, cols]
        return np.array([r0, c0], np.int32), out.reshape(-1, 4)

    @property
    def found(self) -> bool:
        """Whether a target was seen: some foreground and some edges."""
        return bool(np.all(np.isfinite(self.centroid)) and self.count >= 8)


def noise_sigma(image: np.ndarray) -> float:
    """Standard deviation of white noise in an image (0..1 units), from the median absolute Laplacian-like
    difference (Immerkaer's estimator, robust to the target's edges)."""
    f = np.asarray(image, np.float64)
    lap = f[1:-1, 1:-1] * 4 - f[:-2, 1:-1] - f[2:, 1:-1] - f[1:-1, :-2] - f[1:-1, 2:]
    # pixels clipped at 0 (black space) hide half of the noise: measure where the image is not clipped to 0
    live = (f[1:-1, 1:-1] > 0) & (f[:-2, 1:-1] > 0) & (f[2:, 1:-1] > 0) & (f[1:-1, :-2] > 0) & (f[1:-1, 2:] > 0)
    vals = lap[live] if live.mean() > 0.2 else lap.reshape(-1)
    if vals.size == 0:
        return 0.0
    return float(np.median(np.abs(vals)) / 0.6745 / math.sqrt(20.0))


def _largest_component(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = ndimage.sum(mask, lab, index=np.arange(1, n + 1))
    keep = np.flatnonzero(sizes >= 0.05 * sizes.max()) + 1  # the target may fall apart in shadow: keep big pieces
    return np.isin(lab, keep)


@dataclass(frozen=True, eq=False)
class Ridges:
    """Edge pixels of an image: sub-pixel ``u``, ``v`` and gradient direction ``angle`` (radians, dark to bright)
    of each, the smoothed image ``smooth`` and the measured noise ``sigma``."""

    u: np.ndarray
    v: np.ndarray
    angle: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    smooth: np.ndarray
    sigma: float


def _box(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """Rows and columns of a mask's bounding box grown by ``margin`` pixels (the whole image if it is empty)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return slice(0, mask.shape[0]), slice(0, mask.shape[1])
    h, w = mask.shape
    return (
        slice(max(0, rows[0] - margin), min(h, rows[-1] + margin + 1)),
        slice(max(0, cols[0] - margin), min(w, cols[-1] + margin + 1)),
    )


def ridges(
    image: np.ndarray, smoothing: float | None = None, threshold: float | None = None, sigma: float | None = None
) -> Ridges:
    """The gradient's ridges (non-maximum suppressed, moved to their sub-pixel peak) of a grayscale image.

    ``sigma`` is the image's noise if known (a render's is 0); measured otherwise. On a noise-free image the work
    is confined to the box around the non-black pixels."""
    from scipy import ndimage

    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 8:
        raise ValueError(f"refine needs one grayscale image (H, W) of at least 8 x 8 pixels, got shape {img.shape}")
    f = img.astype(np.float64) / 255.0 if img.dtype == np.uint8 else img.astype(np.float64)
    if not np.all(np.isfinite(f)):
        raise ValueError("the image holds NaN or infinite pixels")
    if sigma is None:
        sigma = noise_sigma(f)
    if sigma == 0.0:
        rows, cols = _box(f > 0, 6)
        inner = (
            ridges(f[rows, cols], smoothing, threshold, sigma=-1.0)
            if (rows.stop - rows.start) >= 8
            and (cols.stop - cols.start) >= 8
            and (rows.stop - rows.start, cols.stop - cols.start) != f.shape
            else None
        )
        if inner is not None:
            smooth = np.zeros_like(f)
            smooth[rows, cols] = inner.smooth
            return Ridges(
                inner.u + cols.start,
                inner.v + rows.start,
                inner.angle,
                inner.rows + rows.start,
                inner.cols + cols.start,
                smooth,
                0.0,
            )
    sigma = max(sigma, 0.0)
    s = float(smoothing) if smoothing is not None else smoothing_for(sigma)
    g = ndimage.gaussian_filter(f, s)
    gx = ndimage.sobel(g, axis=1) / 8.0
    gy = ndimage.sobel(g, axis=0) / 8.0
    mag = np.hypot(gx, gy)
    if threshold is None:
        # noise left in the gradient after smoothing: white noise of sigma, Gaussian of s, Sobel's gain
        threshold = max(0.012, 4.0 * (sigma / (2.0 * math.sqrt(math.pi) * s**2) * 0.6))
    angle = np.arctan2(gy, gx)
    q = (np.round(angle / (np.pi / 4)).astype(int)) % 4
    steps = np.array([[0, 1], [1, 1], [1, 0], [1, -1]])  # (dv, du) along the gradient for each quantum
    h, w = f.shape
    pad = np.pad(mag, 1)
    vv, uu = np.mgrid[0:h, 0:w]
    dv, du = steps[q, 0], steps[q, 1]
    ahead = pad[vv + 1 + dv, uu + 1 + du]
    behind = pad[vv + 1 - dv, uu + 1 - du]
    ridge = (mag >= ahead) & (mag > behind) & (mag > threshold)
    ridge[[0, -1], :] = False
    ridge[:, [0, -1]] = False
    rows, cols = np.nonzero(ridge)
    b, m0, a = behind[rows, cols], mag[rows, cols], ahead[rows, cols]
    denom = b - 2 * m0 + a
    offset = np.clip(np.where(denom < 0, 0.5 * (b - a) / np.where(denom < 0, denom, -1.0), 0.0), -0.5, 0.5)
    return Ridges(
        cols + offset * du[rows, cols], rows + offset * dv[rows, cols], angle[rows, cols], rows, cols, g, sigma
    )


def smoothing_for(sigma: float) -> float:
    """The Gaussian's width (px) used on an image of noise ``sigma``: 0.7 px on clean images, up to 3 px."""
    return 0.7 + min(2.3, 18.0 * max(sigma, 0.0))


def foreground_threshold(sigma: float, smoothing: float) -> float:
    """The level (0..1) above which a pixel of an image smoothed by ``smoothing`` px, with noise ``sigma``, counts
    as the target's: 0.02, or four times the noise left after smoothing when that is higher."""
    return max(0.02, 4.0 * sigma / (2.0 * math.sqrt(math.pi) * smoothing))


def foreground(smooth: np.ndarray, sigma: float, smoothing: float) -> np.ndarray:
    """The target's pixels in a smoothed image: above :func:`foreground_threshold`; the largest pieces only."""
    return _largest_component(smooth > foreground_threshold(sigma, smoothing))


def image_edges(image: np.ndarray, smoothing: float | None = None) -> ImageEdges:
    """Edges of one grayscale image ``(H, W)`` (uint8 0..255, or float 0..1); see the module's docstring."""
    from scipy import ndimage

    e = ridges(image, smoothing)
    g, sigma = e.smooth, e.sigma
    h, w = g.shape
    s = float(smoothing) if smoothing is not None else smoothing_for(sigma)
    fg = foreground(g, sigma, s)
    if fg.any():
        vv, uu = np.nonzero(fg)
        centroid = np.array([uu.mean(), vv.mean()])
    else:
        centroid = np.full(2, np.nan)
    point = np.full((BINS, h, w, 2), FAR, np.float32)
    normal = np.zeros((BINS, h, w, 2), np.float32)
    distance = np.full((BINS, h, w), FAR, np.float32)
    # the maps only matter where the model can land: around the target (the whole image when none is found)
    rows, cols = _box(fg, MARGIN)
    inside = (e.rows >= rows.start) & (e.rows < rows.stop) & (e.cols >= cols.start) & (e.cols < cols.stop)
    phase = (e.angle % (2 * np.pi)) / (2 * np.pi / BINS)  # 0..BINS, polarity kept
    for b in range(BINS):
        near = inside & (np.abs(((phase - b + BINS / 2) % BINS) - BINS / 2) < 1.0)
        if not near.any():
            continue
        mask = np.zeros((h, w), bool)
        mask[e.rows[near], e.cols[near]] = True
        index = np.full((h, w), -1)
        index[e.rows[near], e.cols[near]] = np.flatnonzero(near)
        dist, (iv, iu) = ndimage.distance_transform_edt(~mask[rows, cols], return_indices=True)
        j = index[rows, cols][iv, iu]
        point[b, rows, cols, 0] = e.u[j]
        point[b, rows, cols, 1] = e.v[j]
        normal[b, rows, cols, 0] = np.cos(e.angle[j])
        normal[b, rows, cols, 1] = np.sin(e.angle[j])
        distance[b, rows, cols] = dist
    box = (rows.start, rows.stop, cols.start, cols.stop)
    return ImageEdges(point, normal, distance, fg, centroid, sigma, len(e.u), s, box, g)
