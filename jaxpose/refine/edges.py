"""What the refinement matches: sub-pixel edges of the image and of renders of each hypothesis.

Model side: the model's edges are not sampled from its mesh. Each hypothesis is rendered with the images'
lighting and its render's edges are found here exactly as the image's are, then lifted onto the model with the
depth pass (:meth:`jaxpose.refine.Fitter.edge_points`), so only edges that really show are matched.

Image side (:func:`image_edges`, numpy and scipy): the image is smoothed (more when it is noisy: the noise is
measured, not given; :mod:`~jaxpose.refine.sensor`), its gradient's ridges are kept (non-maximum suppression),
each ridge pixel is moved to its sub-pixel peak along the gradient, and for each of :data:`BINS` edge
orientations a nearest-edge map says, for every pixel, where the nearest edge of roughly that orientation lies and
which way it faces. The solver then matches a projected model point to the edge line nearest it with a compatible
orientation (point-to-line), a lookup of constant cost. On a noisy image the foreground is cut after a wider
Gaussian, and a target too dim for its own edges is matched by its foreground's outline. The tunable numbers are
:class:`~jaxpose.refine.config.EdgeConfig`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxpose.refine.config import EdgeConfig
from jaxpose.refine.masks import box, centroid, largest_component
from jaxpose.refine.sensor import foreground_threshold, noise_gain, noise_sigma, smoothing_for

__all__ = [
    "BINS",
    "ImageEdges",
    "Ridges",
    "foreground",
    "image_edges",
    "look",
    "outline_edges",
    "ridges",
    "target_centroid",
    "target_foreground",
]

#: Direction bins of the nearest-edge maps (gradient directions over 360 degrees, so an edge's polarity, dark to
#: bright, counts; each edge goes in the two bins nearest its direction).
BINS = 8


#: A pixel with no edge of a bin's orientation anywhere maps to this far-away point.
FAR = 1.0e4


@dataclass(frozen=True, eq=False)
class ImageEdges:
    """One image's edges, ready for the solver's lookups.

    ``point`` (BINS, H, W, 2): for each pixel, the sub-pixel ``(u, v)`` of the nearest edge pixel of that bin's
    orientation; ``normal`` (BINS, H, W, 2) its unit gradient direction; ``distance`` (BINS, H, W) pixels to it.
    ``mask`` (H, W) is the target's foreground, ``centroid`` ``(u, v)`` its centre (NaN when no target is
    seen), ``sigma`` the measured noise (0..1 units), ``count`` the number of edge pixels and ``smoothing`` the
    Gaussian's width (px) they were found with (renders of hypotheses are smoothed alike), ``level`` the smoothed
    intensity above which a pixel is the target's (renders of hypotheses are cut at it too). On a noisy image
    ``mask_smoothing`` is the wider Gaussian the foreground was found after, and ``outline`` says whether the
    edges are the foreground's outline (a target too dim for its own edges; see :func:`look`: renders of
    hypotheses are looked at the same way), and ``noise_gain`` how much more noise power the image's background
    holds than ``sigma`` predicts (see :func:`noise_gain`).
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
    level: float = 0.02  # the foreground's level in ``smooth`` (renders of hypotheses are cut at the same level)
    mask_smoothing: float | None = None  # noisy images: the wider Gaussian (px) the foreground is found after
    outline: bool = False  # the edges are the foreground's outline (a target too dim for its own edges)
    noise_gain: float = 1.0  # noisy images: the noise power measured in the background over sigma's
    min_edges: int = 8  # edge pixels needed for a target to count as seen (EdgeConfig.min_edges)

    def table(self, windows: tuple[int, ...] = EdgeConfig.windows) -> tuple[np.ndarray, np.ndarray]:
        """The solver's look-up table: ``origin`` (2,) int32, the (row, column) of a square window of side
        ``S`` (the smallest of ``windows``, :attr:`EdgeConfig.windows`, that holds the target's box), and ``table``
        (BINS * S * S, 4): for each bin and pixel of the window, the nearest edge's ``(u, v)`` and unit normal in one
        row (one gather per point, from memory small enough to stay in cache). Outside the window the solver clamps
        to its rim."""
        _, h, w, _ = self.point.shape
        r_lo, r_hi, c_lo, c_hi = self.box if self.box is not None else (0, h, 0, w)
        need = max(r_hi - r_lo, c_hi - c_lo)
        size = next((s for s in sorted(windows) if s >= need), max(h, w))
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
        return bool(np.all(np.isfinite(self.centroid)) and self.count >= self.min_edges)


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


def _unit(image: np.ndarray) -> np.ndarray:
    """A grayscale image as float64 intensities 0..1 (uint8 divided by 255, floats as they are)."""
    img = np.asarray(image)
    return img.astype(np.float64) / 255.0 if img.dtype == np.uint8 else img.astype(np.float64)


def ridges(
    image: np.ndarray,
    smoothing: float | None = None,
    threshold: float | None = None,
    sigma: float | None = None,
    edges: bool = True,
) -> Ridges:
    """The gradient's ridges (non-maximum suppressed, moved to their sub-pixel peak) of a grayscale image.

    ``sigma`` is the image's noise if known (a render's is 0); measured otherwise. On a noise-free image the work
    is confined to the box around the non-black pixels. Without ``edges`` only the smoothed image is made (no
    edge pixels: what a render-and-compare score needs)."""
    from scipy import ndimage

    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 8:
        raise ValueError(f"refine needs one grayscale image (H, W) of at least 8 x 8 pixels, got shape {img.shape}")
    f = _unit(img)
    if not np.all(np.isfinite(f)):
        raise ValueError("the image holds NaN or infinite pixels")
    if sigma is None:
        sigma = noise_sigma(f)
    if sigma == 0.0:
        rows, cols = box(f > 0, 6)
        inner = (
            ridges(f[rows, cols], smoothing, threshold, sigma=-1.0, edges=edges)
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
    if not edges:
        none = np.zeros(0)
        return Ridges(none, none, none, none.astype(np.intp), none.astype(np.intp), g, sigma)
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


def foreground(smooth: np.ndarray, sigma: float, smoothing: float, level: float | None = None) -> np.ndarray:
    """The target's pixels in a smoothed image: above ``level`` (default :func:`foreground_threshold`); the largest
    pieces only."""
    level = foreground_threshold(sigma, smoothing) if level is None else level
    return largest_component(smooth > level)


def outline_edges(mask: np.ndarray, smoothing: float = EdgeConfig.outline_smoothing) -> Ridges:
    """The edges of a foreground mask's outline (its gradient points into the target, as a lit target's edges
    do against black space), found in the mask blurred by ``smoothing`` px (:attr:`EdgeConfig.outline_smoothing`)."""
    return ridges(np.asarray(mask, np.float64), smoothing, sigma=0.0)


def look(
    image: np.ndarray,
    smoothing: float,
    level: float,
    mask_smoothing: float | None = None,
    outline: bool = False,
    sigma: float | None = 0.0,
    edges: bool = True,
    outline_smoothing: float = EdgeConfig.outline_smoothing,
) -> tuple[Ridges, np.ndarray]:
    """An image's edges and foreground, found the one way used for the observed image and for every render of a
    hypothesis (so that the two compare like with like): the gradient's ridges after a Gaussian of ``smoothing``
    px, and the foreground above ``level``.

    With ``mask_smoothing`` (noisy images) the foreground is found after that wider Gaussian instead: a dim face
    under noise breaks into specks at the edges' width, its region is whole when smoothed more. With ``outline``
    the edges are the foreground's outline instead of the ridges (a target too dim for its own edges to stand out
    of the noise; its region's boundary does, blurred by ``outline_smoothing`` px). ``sigma`` is the noise for the
    ridges' threshold (0: a render; None: measured). Without ``edges`` the edges are left empty (the smoothed image
    and the foreground only)."""
    e = ridges(image, smoothing, sigma=sigma, edges=edges)
    if mask_smoothing is None:
        fg = foreground(e.smooth, 0.0, smoothing, level)
    else:
        fg = _wide_foreground(image, mask_smoothing, level)
    return (_edges_of_outline(e, outline_edges(fg, outline_smoothing)) if outline and edges else e), fg


def _wide_foreground(image: np.ndarray, mask_smoothing: float, level: float) -> np.ndarray:
    """The foreground of an image (uint8 or 0..1) after a Gaussian of ``mask_smoothing`` px, above ``level``."""
    from scipy import ndimage

    return foreground(ndimage.gaussian_filter(_unit(image), mask_smoothing), 0.0, mask_smoothing, level)


def _edges_of_outline(e: Ridges, o: Ridges) -> Ridges:
    """The outline's edge pixels ``o`` in place of the ridges of ``e`` (keeping ``e``'s smoothed image and noise)."""
    return Ridges(o.u, o.v, o.angle, o.rows, o.cols, e.smooth, e.sigma)


def _target_foreground(e: Ridges, image: np.ndarray, smoothing: float | None, config: EdgeConfig):
    """The smoothing (px), the wider mask smoothing (noisy images, else None), the foreground level and the
    foreground of ``image``, from its ridges ``e`` (their smoothed image and measured noise)."""
    s = float(smoothing) if smoothing is not None else smoothing_for(e.sigma)
    mask_smoothing = min(config.mask_widening * s, config.max_smoothing) if e.sigma > 0 else None
    level = foreground_threshold(e.sigma, s if mask_smoothing is None else mask_smoothing)
    if mask_smoothing is None:
        return s, None, level, foreground(e.smooth, e.sigma, s, level)
    return s, mask_smoothing, level, _wide_foreground(image, mask_smoothing, level)


def image_edges(image: np.ndarray, smoothing: float | None = None, config: EdgeConfig = EdgeConfig()) -> ImageEdges:
    """Edges of one grayscale image ``(H, W)`` (uint8 0..255, or float 0..1), found as ``config`` says; see the
    module's docstring. ``smoothing``: the Gaussian's width (px; by default chosen from the measured noise)."""
    if not isinstance(config, EdgeConfig):
        raise ValueError(f"config must be an EdgeConfig, got {config!r}")
    from scipy import ndimage

    e = ridges(image, smoothing)  # checks the image, measures its noise
    sigma, g = e.sigma, e.smooth
    h, w = g.shape
    # the same as look(image, s, level, mask_smoothing, outline, sigma=sigma), reusing the ridges found above
    s, mask_smoothing, level, fg = _target_foreground(e, image, smoothing, config)
    outline = False
    if mask_smoothing is not None:
        o = outline_edges(fg, config.outline_smoothing)
        # a target too dim for its own edges (fewer ridge pixels than a share of its outline's): the outline instead
        outline = len(e.u) < max(config.min_edges, config.outline_share * len(o.u))
        if outline:
            e = _edges_of_outline(e, o)
    middle = centroid(fg)
    point = np.full((BINS, h, w, 2), FAR, np.float32)
    normal = np.zeros((BINS, h, w, 2), np.float32)
    distance = np.full((BINS, h, w), FAR, np.float32)
    # the maps only matter where the model can land: around the target (the whole image when none is found)
    rows, cols = box(fg, config.margin)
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
    filled = (rows.start, rows.stop, cols.start, cols.stop)
    gain = noise_gain(_unit(image), fg, sigma, config.margin) if sigma > 0 else 1.0
    return ImageEdges(
        point,
        normal,
        distance,
        fg,
        middle,
        sigma,
        len(e.u),
        s,
        filled,
        g,
        level,
        mask_smoothing,
        outline,
        gain,
        config.min_edges,
    )


def target_foreground(image: np.ndarray, config: EdgeConfig = EdgeConfig()) -> np.ndarray:
    """The target's foreground mask (H, W) bool of one grayscale image: :func:`image_edges`' ``mask``, without
    the edge maps."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"the target's foreground needs one grayscale image (H, W), got shape {img.shape}")
    return _target_foreground(ridges(img, edges=False), img, None, config)[3]


def target_centroid(image: np.ndarray, config: EdgeConfig = EdgeConfig()) -> np.ndarray:
    """The ``(u, v)`` pixel centroid of one grayscale image's target foreground (NaN when no target is seen): the
    same as :func:`image_edges`' ``centroid``, without the edge maps. The ray through it is the line of sight that
    :func:`jaxpose.refine.starts_from_labels` turns a label's pose onto."""
    return centroid(target_foreground(image, config))
