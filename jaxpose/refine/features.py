"""What the refinement matches: sub-pixel edges of the image and of renders of each hypothesis.

Model side: the model's edges are not sampled from its mesh. Each hypothesis is rendered with the images'
lighting and its render's edges are found here exactly as the image's are, then lifted onto the model with the
depth pass (:meth:`jaxpose.refine.Refiner.edge_points`), so only edges that really show are matched.

Image side (:func:`image_edges`, numpy and scipy): the image is smoothed (more when it is noisy: the noise is
measured, not given), its gradient's ridges are kept (non-maximum suppression), each ridge pixel is moved to
its sub-pixel peak along the gradient, and for each of ``BINS`` edge orientations a nearest-edge map says, for
every pixel, where the nearest edge of roughly that orientation lies and which way it faces. The solver then
matches a projected model point to the edge line nearest it with a compatible orientation (point-to-line), a
lookup of constant cost.

Noisy images (the sensor adds white noise and clips to 0..1, so black space reads max(0, n)): the noise is read
from that clipped background (:func:`noise_sigma`), the foreground is cut above its level after a wider
Gaussian, and every render of a hypothesis is read as the noisy sensor would on average (:func:`observed`) and
looked at the same way as the image (:func:`look`); a target too dim for its own edges is matched by its
foreground's outline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BINS",
    "CENTRE_BEYOND",
    "centred",
    "ImageEdges",
    "Ridges",
    "foreground",
    "image_edges",
    "look",
    "noise_gain",
    "noise_sigma",
    "observed",
    "observed_variance",
    "outline_edges",
    "render_level",
    "ridges",
    "smoothing_for",
    "target_centroid",
    "target_foreground",
    "turned_view",
    "view_turn",
]

#: Direction bins of the nearest-edge maps (gradient directions over 360 degrees, so an edge's polarity, dark to
#: bright, counts; each edge goes in the two bins nearest its direction).
BINS = 8
#: Pixels around the target's box where the nearest-edge maps are filled.
MARGIN = 24
#: Sides of the square windows the solver's look-up tables come in (fixed sizes: one compilation each).
WINDOWS = (64, 96, 128, 192, 256)
#: Edge pixels an image needs for a target to count as seen.
MIN_EDGES = 8
#: :func:`centred` moves a target whose centroid lies further than this share of the image's width from its centre
#: (10 px of 227). Boresight-centred training images (clean-3k) put the lit centroid up to 9.6 px off centre (400
#: of them), the attitude's doing: a classifier trained on them reads that offset as part of the view, so a target
#: within it is left where it is.
CENTRE_BEYOND = 10.0 / 227.0
#: On a noisy image the foreground is found after a Gaussian this many times wider than the edges' (at most
#: MAX_SMOOTHING px): a dim face's region shows where its edges do not.
MASK_WIDENING = 2.25
MAX_SMOOTHING = 8.0
#: The blur (px) of a foreground mask whose outline gives the edges (see :func:`outline_edges`).
OUTLINE_SMOOTHING = 1.0
#: A noisy image whose ridge pixels number fewer than this share of its foreground outline's pixels is matched by
#: its outline (see :func:`look`).
OUTLINE_SHARE = 0.25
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
        return bool(np.all(np.isfinite(self.centroid)) and self.count >= MIN_EDGES)


def _quantile_levels(values: np.ndarray, p: float) -> float:
    """The ``p`` quantile of intensities (0..1) read on the sensor's 256 levels, interpolated within the level
    where the distribution crosses ``p`` (each level holds the readings within half a step of it): a plain
    quantile of uint8 data is off by up to half a step, a tenth of a small sigma."""
    levels = np.rint(np.asarray(values, np.float64) * 255.0).astype(np.int64)
    lo = max(int(levels.min()), 0)
    cdf = np.cumsum(np.bincount(levels - lo)) / levels.size
    k = int(np.searchsorted(cdf, p))  # first level (from lo) whose cdf reaches p
    if lo + k == 0:
        return 0.0  # level 0 also holds all that was clipped below it: nothing to interpolate
    below = cdf[k - 1] if k > 0 else 0.0
    frac = (p - below) / max(cdf[k] - below, 1e-12)
    return max((lo + k - 0.5 + frac) / 255.0, 0.0)


def noise_sigma(image: np.ndarray) -> float:
    """Standard deviation of white noise in an image (0..1 units).

    Against black space the sensor clips the noise at 0: a black pixel reads max(0, n), zero half of the time,
    and its quantiles are the noise's (the 75th is 0.6745 sigma). Where a fifth of the image or more lies in
    such clipped background (pixels whose 7 x 7 window is at least 40 % exact zeros: a lit target's pixels
    are seldom zero), sigma is read from those pixels' 75th percentile; a noise-free render's background is all
    zeros and gives 0. Elsewhere (no black background) it is Immerkaer's estimator: the median absolute
    Laplacian-like difference over the pixels whose neighbours are all unclipped, robust to the target's edges."""
    from scipy import ndimage

    f = np.asarray(image, np.float64)
    zeros = ndimage.uniform_filter((f <= 0).astype(np.float64), 7, mode="nearest")
    background = zeros >= 0.4
    if background.mean() >= 0.2:
        return _quantile_levels(f[background], 0.75) / 0.6745
    unclipped = (f > 0) & (f < 1)
    live = (
        unclipped[1:-1, 1:-1] & unclipped[:-2, 1:-1] & unclipped[2:, 1:-1] & unclipped[1:-1, :-2] & unclipped[1:-1, 2:]
    )
    lap = f[1:-1, 1:-1] * 4 - f[:-2, 1:-1] - f[2:, 1:-1] - f[1:-1, :-2] - f[1:-1, 2:]
    vals = lap[live] if live.mean() > 0.2 else lap.reshape(-1)
    if vals.size == 0:
        return 0.0
    return float(np.median(np.abs(vals)) / 0.6745 / math.sqrt(20.0))


def _largest_component(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.reshape(-1), minlength=n + 1)
    sizes[0] = 0  # the background
    return (sizes >= 0.05 * sizes.max())[lab]  # the target may fall apart in shadow: keep big pieces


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
        rows, cols = _box(f > 0, 6)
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


def smoothing_for(sigma: float) -> float:
    """The Gaussian's width (px) used on an image of noise ``sigma``: 0.7 px on clean images, up to 3 px."""
    return 0.7 + min(2.3, 18.0 * max(sigma, 0.0))


def foreground_threshold(sigma: float, smoothing: float) -> float:
    """The level (0..1) above which a pixel of an image smoothed by ``smoothing`` px, with noise ``sigma``, counts
    as the target's: 0.02, or, when that is higher, the level of smoothed black space plus five times the noise
    left on it. Black space with noise clipped at 0 is not black: its pixels are max(0, n), of mean 0.40 sigma
    and standard deviation 0.58 sigma, and a Gaussian of ``s`` px leaves 1 / (2 sqrt(pi) s) of that spread."""
    s = max(float(smoothing), 0.5)
    sigma = max(float(sigma), 0.0)
    return max(0.02, 0.40 * sigma + 5.0 * 0.58 * sigma / (2.0 * math.sqrt(math.pi) * s))


def _clipped_moments(x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The first two moments, E[c] and E[c^2], of c = clip(x + n, 0, 1) with n ~ N(0, sigma^2) (sigma > 0): the
    truncated moments of a standard normal on (a, b) = (-x / sigma, (1 - x) / sigma), plus P(x + n >= 1) for the
    readings clipped at 1."""
    from scipy.special import ndtr

    a, b = -x / sigma, (1.0 - x) / sigma
    pdf = 1.0 / math.sqrt(2.0 * math.pi)
    phi_a, phi_b = pdf * np.exp(-0.5 * a * a), pdf * np.exp(-0.5 * b * b)
    inside, above = ndtr(b) - ndtr(a), 1.0 - ndtr(b)
    first = x * inside + sigma * (phi_a - phi_b) + above
    second = x * x * inside + 2.0 * x * sigma * (phi_a - phi_b) + sigma * sigma * (inside + a * phi_a - b * phi_b)
    return first, second + above


def observed(image: np.ndarray, sigma: float) -> np.ndarray:
    """What a sensor with white noise ``sigma`` clipped to 0..1 reads on average where the noise-free image is
    ``image`` (0..1): the mean of clip(x + n, 0, 1), n ~ N(0, sigma^2). Renders of hypotheses go through it before
    they are compared with a noisy image, whose black space reads 0.40 sigma and whose dim faces read brighter
    than they are. The identity when ``sigma`` is 0."""
    x = np.asarray(image, np.float64)
    return x if sigma <= 0.0 else _clipped_moments(x, sigma)[0]


def observed_variance(image: np.ndarray, sigma: float) -> np.ndarray:
    """The variance of that reading, Var clip(x + n, 0, 1) with n ~ N(0, sigma^2), where the noise-free image is
    ``image`` (0..1): what a perfect fit leaves between a noisy image and :func:`observed` of its render, pixel by
    pixel (a clipped pixel varies less than one in mid-range). Zero when ``sigma`` is 0."""
    x = np.asarray(image, np.float64)
    if sigma <= 0.0:
        return np.zeros_like(x)
    first, second = _clipped_moments(x, sigma)
    return np.maximum(second - first**2, 0.0)


def render_level(level: float, sigma: float) -> float:
    """The noise-free intensity whose :func:`observed` reading under noise ``sigma`` is ``level``: where a render
    is cut to compare with a noisy image's foreground (``level`` itself when ``sigma`` is 0)."""
    if sigma <= 0.0:
        return float(level)
    lo, hi = -1.0, 1.0  # observed() rises monotonically; bisect
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(observed(np.array(mid), sigma)) < level else (lo, mid)
    return max(0.5 * (lo + hi), 0.0)


def foreground(smooth: np.ndarray, sigma: float, smoothing: float, level: float | None = None) -> np.ndarray:
    """The target's pixels in a smoothed image: above ``level`` (default :func:`foreground_threshold`); the largest
    pieces only."""
    level = foreground_threshold(sigma, smoothing) if level is None else level
    return _largest_component(smooth > level)


def outline_edges(mask: np.ndarray) -> Ridges:
    """The edges of a foreground mask's outline (its gradient points into the target, as a lit target's edges
    do against black space), found in the mask blurred by :data:`OUTLINE_SMOOTHING` px."""
    return ridges(np.asarray(mask, np.float64), OUTLINE_SMOOTHING, sigma=0.0)


def look(
    image: np.ndarray,
    smoothing: float,
    level: float,
    mask_smoothing: float | None = None,
    outline: bool = False,
    sigma: float | None = 0.0,
    edges: bool = True,
) -> tuple[Ridges, np.ndarray]:
    """An image's edges and foreground, found the one way used for the observed image and for every render of a
    hypothesis (so that the two compare like with like): the gradient's ridges after a Gaussian of ``smoothing``
    px, and the foreground above ``level``.

    With ``mask_smoothing`` (noisy images) the foreground is found after that wider Gaussian instead: a dim face
    under noise breaks into specks at the edges' width, its region is whole when smoothed more. With ``outline``
    the edges are the foreground's outline instead of the ridges (a target too dim for its own edges to stand out
    of the noise; its region's boundary does). ``sigma`` is the noise for the ridges' threshold (0: a render;
    None: measured). Without ``edges`` the edges are left empty (the smoothed image and the foreground only)."""
    e = ridges(image, smoothing, sigma=sigma, edges=edges)
    if mask_smoothing is None:
        fg = foreground(e.smooth, 0.0, smoothing, level)
    else:
        fg = _wide_foreground(image, mask_smoothing, level)
    return (_edges_of_outline(e, outline_edges(fg)) if outline and edges else e), fg


def _wide_foreground(image: np.ndarray, mask_smoothing: float, level: float) -> np.ndarray:
    """The foreground of an image (uint8 or 0..1) after a Gaussian of ``mask_smoothing`` px, above ``level``."""
    from scipy import ndimage

    return foreground(ndimage.gaussian_filter(_unit(image), mask_smoothing), 0.0, mask_smoothing, level)


def _edges_of_outline(e: Ridges, o: Ridges) -> Ridges:
    """The outline's edge pixels ``o`` in place of the ridges of ``e`` (keeping ``e``'s smoothed image and noise)."""
    return Ridges(o.u, o.v, o.angle, o.rows, o.cols, e.smooth, e.sigma)


def _target_foreground(e: Ridges, image: np.ndarray, smoothing: float | None):
    """The smoothing (px), the wider mask smoothing (noisy images, else None), the foreground level and the
    foreground of ``image``, from its ridges ``e`` (their smoothed image and measured noise)."""
    s = float(smoothing) if smoothing is not None else smoothing_for(e.sigma)
    mask_smoothing = min(MASK_WIDENING * s, MAX_SMOOTHING) if e.sigma > 0 else None
    level = foreground_threshold(e.sigma, s if mask_smoothing is None else mask_smoothing)
    if mask_smoothing is None:
        return s, None, level, foreground(e.smooth, e.sigma, s, level)
    return s, mask_smoothing, level, _wide_foreground(image, mask_smoothing, level)


def _centroid(mask: np.ndarray) -> np.ndarray:
    """The ``(u, v)`` centroid of a mask's pixels (NaN for an empty mask)."""
    if not mask.any():
        return np.full(2, np.nan)
    vv, uu = np.nonzero(mask)
    return np.array([uu.mean(), vv.mean()])


def image_edges(image: np.ndarray, smoothing: float | None = None) -> ImageEdges:
    """Edges of one grayscale image ``(H, W)`` (uint8 0..255, or float 0..1); see the module's docstring."""
    from scipy import ndimage

    e = ridges(image, smoothing)  # checks the image, measures its noise
    sigma, g = e.sigma, e.smooth
    h, w = g.shape
    # the same as look(image, s, level, mask_smoothing, outline, sigma=sigma), reusing the ridges found above
    s, mask_smoothing, level, fg = _target_foreground(e, image, smoothing)
    outline = False
    if mask_smoothing is not None:
        o = outline_edges(fg)
        # a target too dim for its own edges (fewer ridge pixels than a share of its outline's): the outline instead
        outline = len(e.u) < max(MIN_EDGES, OUTLINE_SHARE * len(o.u))
        if outline:
            e = _edges_of_outline(e, o)
    centroid = _centroid(fg)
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
    gain = noise_gain(_unit(image), fg, sigma) if sigma > 0 else 1.0
    return ImageEdges(
        point, normal, distance, fg, centroid, sigma, len(e.u), s, box, g, level, mask_smoothing, outline, gain
    )


def noise_gain(image: np.ndarray, mask: np.ndarray, sigma: float) -> float:
    """The noise power of a noisy image (0..1) in its background, measured over predicted from ``sigma``: the
    background is black space away from the target's box (:data:`MARGIN` px), where each pixel reads max(0, n)
    (and the sensor's rounding), whose variance ``sigma`` predicts as :func:`observed_variance` of 0.
    :func:`noise_sigma` reads sigma to a per cent or two (its quantile is read where black space is most often
    zero, a little low), which is 2-4 % of the noise power: where a dim target's whole signal is a few times the
    noise left after smoothing, that is enough to make a perfect fit look a tenth worse. Raw pixels, not smoothed
    ones: 40000 of them pin the variance to about a per cent, where smoothing would leave a few hundred
    independent values. 1 where fewer than 2000 pixels qualify."""
    rows, cols = _box(mask, MARGIN)
    far = np.ones(image.shape, bool)
    far[rows, cols] = False
    predicted = float(observed_variance(np.array(0.0), sigma))
    if far.sum() < 2000 or predicted <= 0:
        return 1.0
    return float(np.var(image[far])) / predicted


def target_foreground(image: np.ndarray) -> np.ndarray:
    """The target's foreground mask (H, W) bool of one grayscale image: :func:`image_edges`' ``mask``, without
    the edge maps."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"the target's foreground needs one grayscale image (H, W), got shape {img.shape}")
    return _target_foreground(ridges(img, edges=False), img, None)[3]


def target_centroid(image: np.ndarray) -> np.ndarray:
    """The ``(u, v)`` pixel centroid of one grayscale image's target foreground (NaN when no target is seen): the
    same as :func:`image_edges`' ``centroid``, without the edge maps. The ray through it is the line of sight that
    :func:`jaxpose.refine.starts_from_labels` turns a label's pose onto."""
    return _centroid(target_foreground(image))


def view_turn(centroid, camera, beyond: float = CENTRE_BEYOND) -> np.ndarray:
    """The turn (w, x, y, z) that :func:`turned_view` applies for a target whose foreground centroid is
    ``centroid`` (u, v): the least rotation taking the boresight onto the centroid's ray, or the identity for a
    target within ``beyond`` (a share of the width) of the centre or none seen (NaN), without resampling."""
    from jaxpose.refine.refiner import _rotation_between

    u, v = np.asarray(centroid, np.float64)
    w, h = camera.width, camera.height
    if not (np.isfinite(u) and np.isfinite(v) and math.hypot((w - 1) / 2 - u, (h - 1) / 2 - v) > beyond * w):
        return np.array([1.0, 0.0, 0.0, 0.0])
    ray = np.array([[(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0]])
    return _rotation_between(np.array([[0.0, 0.0, 1.0]]), ray)[0]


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

    from jaxpose.refine.refiner import _quat_matrix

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
    rot = np.asarray(_quat_matrix(turn[None]), np.float64)[0]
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
