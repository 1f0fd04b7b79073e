"""A sky that is not black (the Earth behind the target): the target cut out of it near the starts before the
refinement sees the image.

Everything the refinement matches assumes black space behind the target: its foreground is the image above a low
level, the starts are moved onto that foreground's centroid, the silhouettes' overlap and the edges are taken of
it. With the Earth behind, the Earth's disk is taken for the target (experiments/domain_shift.py's ``earth``: the
refined answers 124 deg and 79 % of the range off on average). :func:`cleared` finds the target from the starts
instead:

1. the region where the target can be is the starts' silhouettes (their depth pass) grown by a share of their
   size (:attr:`~jaxpose.refine.config.BackgroundConfig.reach`: a start 10 deg and 5 % off holds the truth);
2. whether the sky needs clearing (``mode="auto"``, :func:`needs_clearing`): part of the image's foreground lies
   far outside that region and runs off the frame; on black space (every dataset rendered without a background)
   nothing is changed, bit for bit;
3. each pixel of the region is labelled target or background by a minimum graph cut (scipy's maximum flow):
   the target's intensity histogram is taken from the pixels the starts cover and from the refiner's renders of
   them, the background's from a ring about the region; a prior from the starts' shape (likely deep inside them,
   unlikely at the reach) and a contrast-sensitive smoothness term, so the cut follows the target's outline;
4. a piece of the foreground that lies wholly inside the region over black space is the target's as it is (the
   cut would trim its faint parts against the dark), and pieces that touch no start are dropped;
5. the image handed on is the target's pixels over black: the rest of the refinement runs unchanged.

Where a face is as dark or as bright as the Earth behind it, only the shape prior decides, and the cut can take a
piece of ocean or cloud for the target (docs/domain-shift.md measures how often). Pure numpy and scipy (testable
on arrays); only the starts' silhouettes and renders need the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxpose.refine.config import BackgroundConfig
from jaxpose.refine.edges import _unit
from jaxpose.refine.masks import box

__all__ = ["METHODS", "Cleared", "cleared", "needs_clearing", "region"]

#: How the target is told from the background: ``"cut"`` (a minimum graph cut of intensity histograms, a shape
#: prior and a contrast-sensitive smoothness) and ``"flood"`` (the background followed in from outside the region
#: up to the image's edges).
METHODS = ("cut", "flood")


@dataclass(frozen=True, eq=False)
class Cleared:
    """An image's target over black space (``image``, float64 0..1, the shape of the input), the target's mask
    (``mask``) and the region where the target was looked for (``region``)."""

    image: np.ndarray
    mask: np.ndarray
    region: np.ndarray


def region(silhouettes: np.ndarray, config: BackgroundConfig = BackgroundConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The distance (px, (H, W)) of every pixel from the starts' silhouettes ``silhouettes`` (K, H, W) bool and
    the reach (px) within which the target can be: ``config.reach`` times the side of a square of their union's
    area, plus ``config.margin``."""
    from scipy import ndimage

    union = np.asarray(silhouettes, bool).any(axis=0)
    if not union.any():
        raise ValueError("no start's silhouette falls in the image: the target's region cannot be found")
    rows, cols = box(union, 0)
    size = max(rows.stop - rows.start, cols.stop - cols.start)
    reach = float(config.reach * size + config.margin)
    return ndimage.distance_transform_edt(~union), reach


def needs_clearing(raw: np.ndarray, distance: np.ndarray, reach: float, config: BackgroundConfig) -> bool:
    """Whether more than ``config.stray`` of the image's own foreground ``raw`` (H, W) bool (its bright pixels, as
    the refinement finds them on black space) lies farther than twice ``reach`` from every start, with at least
    ``config.edge_pixels`` of that on the frame's edge: a sky that is not black."""
    raw = np.asarray(raw, bool)
    far = raw & (distance > 2.0 * reach)
    edge = np.zeros_like(far)
    edge[[0, -1], :] = edge[:, [0, -1]] = True
    return bool(np.sum(far) > config.stray * max(int(raw.sum()), 1) and np.sum(far & edge) >= config.edge_pixels)


def _bin(values: np.ndarray, bins: int) -> np.ndarray:
    return np.clip((values * bins).astype(int), 0, bins - 1)


def _density(values: np.ndarray, weights: np.ndarray, bins: int) -> np.ndarray:
    """The weighted histogram (``bins`` over 0..1, smoothed by a bin, a floor of 1e-3 of the mean, summing to 1)
    of ``values`` (n,)."""
    from scipy.ndimage import gaussian_filter1d

    hist = np.bincount(_bin(values, bins), weights=weights, minlength=bins).astype(np.float64)
    hist = gaussian_filter1d(hist, 1.0, mode="nearest")
    hist = hist / max(hist.sum(), 1e-12) + 1e-3 / bins
    return hist / hist.sum()


def _min_cut(smooth: np.ndarray, fg_cost: np.ndarray, bg_cost: np.ndarray, weight: float) -> np.ndarray:
    """The labelling (H, W) bool, True for the target, of least energy: ``fg_cost`` where a pixel is the target's,
    ``bg_cost`` where it is the background's (nats; inf: never), and for each pair of 8-neighbours labelled
    apart ``weight`` x exp(-beta d^2) / their distance, d their difference in ``smooth`` and beta one over twice
    its mean square (a contrast-sensitive Potts term: the cut follows edges). Solved exactly as a minimum s-t cut
    (scipy's Dinic maximum flow, integer capacities of a hundredth of a nat)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    h, w = smooth.shape
    n = h * w
    index = np.arange(n).reshape(h, w)
    pairs = []
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        left, right = (slice(0, w - du), slice(du, w)) if du >= 0 else (slice(-du, w), slice(0, w + du))
        a, b = index[: h - dv, left], index[dv:, right]
        pairs.append((a.ravel(), b.ravel(), float(np.hypot(dv, du))))
    diffs = [(smooth.ravel()[a] - smooth.ravel()[b]) ** 2 for a, b, _ in pairs]
    beta = 1.0 / (2.0 * max(float(np.mean(np.concatenate(diffs))), 1e-8))
    scale, big = 100.0, 2**30
    rows, cols, caps = [], [], []
    for (a, b, dist), d2 in zip(pairs, diffs, strict=True):
        cap = np.maximum(np.rint(scale * weight * np.exp(-beta * d2) / dist), 1).astype(np.int64)
        rows += [a, b]
        cols += [b, a]
        caps += [cap, cap]
    source, sink = n, n + 1
    every = np.arange(n)

    def terminal(cost):
        return np.where(np.isfinite(cost), np.minimum(np.rint(scale * cost), big), big).astype(np.int64)

    rows += [np.full(n, source), every]
    cols += [every, np.full(n, sink)]
    caps += [terminal(bg_cost.ravel()), terminal(fg_cost.ravel())]
    graph = csr_matrix(
        (np.concatenate(caps).astype(np.int32), (np.concatenate(rows), np.concatenate(cols))), shape=(n + 2, n + 2)
    )
    flow = maximum_flow(graph, source, sink, method="dinic").flow
    residual = graph - flow
    residual.data = np.where(residual.data > 0, 1, 0).astype(np.int32)
    residual.eliminate_zeros()
    reached = breadth_first_order(residual, source, directed=True, return_predecessors=False)
    target = np.zeros(n + 2, bool)
    target[reached] = True
    return target[:n].reshape(h, w)


def cleared(
    image: np.ndarray,
    silhouettes: np.ndarray,
    raw: np.ndarray,
    level: float,
    noise: float,
    config: BackgroundConfig = BackgroundConfig(),
    renders: np.ndarray | None = None,
    method: str = "cut",
) -> Cleared | None:
    """The target of ``image`` (H, W; uint8 or 0..1) over black space, found near the starts' ``silhouettes``
    (K, H, W) bool: None where the sky needs no clearing (``config.mode`` ``"auto"`` and :func:`needs_clearing`
    says no, or ``"never"``). ``raw`` is the image's own foreground as found on black space, ``level`` its
    foreground level (0..1) and ``noise`` its measured noise sigma (0..1); ``renders`` (K, H, W), where given, the
    starts drawn by the refiner (what the target looks like: half of the target's histogram). See the module's
    docstring."""
    from scipy import ndimage

    if config.mode == "never":
        return None
    f = _unit(image)
    distance, reach = region(silhouettes, config)
    if config.mode == "auto" and not needs_clearing(np.asarray(raw, bool), distance, reach, config):
        return None
    if method not in METHODS:
        raise ValueError(f"the background's method must be one of {METHODS}, got {method!r}")
    inside = distance <= reach
    rows, cols = box(inside, config.ring)
    crop = (rows, cols)
    g = ndimage.gaussian_filter(f, config.smoothing)[crop]
    starts = np.asarray(silhouettes, bool).any(axis=0)[crop]
    near = inside[crop]
    if method == "cut":
        target = _cut(g, starts, near, distance[crop], reach, renders, crop, config)
    else:
        target = _flood(f[crop], near, level, noise, config)
    # a piece of the foreground that lies wholly inside the region, over black space, is the target's as it is
    # (a cut would trim its faint parts and antennas against the dark): the method decides only where the target
    # runs into the bright background
    bright = g > level
    pieces, _ = ndimage.label(bright, np.ones((3, 3), bool))
    rim = ~near
    rim[[0, -1], :] = rim[:, [0, -1]] = True
    merged = np.unique(pieces[rim & bright])
    target |= near & bright & ~np.isin(pieces, merged)
    lab, n = ndimage.label(target)
    if n:
        touching = np.unique(lab[starts & (lab > 0)])
        target = np.isin(lab, touching[touching > 0])
    mask = np.zeros(f.shape, bool)
    mask[crop] = target
    return Cleared(np.where(mask, f, 0.0), mask, inside)


def _cut(g, starts, near, out, reach: float, renders, crop, config: BackgroundConfig) -> np.ndarray:
    """The ``"cut"`` method: the region's pixels labelled by a minimum graph cut (see the module's docstring)."""
    from scipy import ndimage

    # the starts' shape as a prior: even at their outline, most likely deep inside them, unlikely at the reach
    signed = np.where(starts, -ndimage.distance_transform_edt(starts), out)
    prior = np.clip(config.outline_prior - (config.outline_prior - 0.05) * signed / reach, 0.02, 0.95)
    values = np.sqrt(np.clip(g, 0.0, 1.0)).ravel()  # binned on a square-root scale: dim faces apart from black
    which = _bin(values, config.bins)
    # the target's histogram from the pixels the starts cover (and what the refiner draws there), the background's
    # from the ring about the region
    fg_hist = _density(values, starts.ravel().astype(np.float64), config.bins)
    if renders is not None:
        drawn = np.sqrt(np.clip(ndimage.gaussian_filter(_unit(renders).max(axis=0), config.smoothing)[crop], 0, 1))
        fg_hist = 0.5 * (fg_hist + _density(drawn[starts], np.ones(int(starts.sum())), config.bins))
    fg = -np.log(fg_hist)[which].reshape(g.shape)
    bg = -np.log(_density(values, (~near).ravel().astype(np.float64), config.bins))[which].reshape(g.shape)
    fg_cost = np.where(near, fg - np.log(prior), np.inf)
    bg_cost = np.where(near, bg - np.log1p(-prior), 0.0)
    return _min_cut(g, fg_cost, bg_cost, config.smoothness) & near


def _flood(f: np.ndarray, near: np.ndarray, level: float, noise: float, config: BackgroundConfig) -> np.ndarray:
    """The ``"flood"`` method: the image's edges of real contrast (the gradient's ridges, a pixel thicker) are
    walls, and the bright pieces between them that reach outside the region are background (the Earth's disk and
    limb run on beyond any target; the target's faces are closed in by its outline). The walls' own bright pixels
    go to the target where no background reaches them (an antenna against space) or where they are nearer the
    target's pixels about them than the background's (an outline's mixed pixels)."""
    from scipy import ndimage

    from jaxpose.refine.edges import ridges

    e = ridges(f, config.smoothing, sigma=noise)
    g = e.smooth
    mag = np.hypot(ndimage.sobel(g, axis=1), ndimage.sobel(g, axis=0)) / 8.0
    keep = mag[e.rows, e.cols] >= max(config.edge, 4.0 * noise / (2.0 * np.sqrt(np.pi)))
    strong = np.zeros(g.shape, bool)
    strong[e.rows[keep], e.cols[keep]] = True
    bright = g > level
    # the wall a pixel thicker, the flood 8-connected: a strip along an edge (a limb smoothed above the level) is
    # part of the wall, not a way around it
    wall = ndimage.binary_dilation(strong, ndimage.generate_binary_structure(2, 1))
    lab, _ = ndimage.label(bright & ~wall, np.ones((3, 3), bool))
    outside = np.unique(lab[~near & (lab > 0)])
    inner = near & (lab > 0) & ~np.isin(lab, outside)
    flooded = (lab > 0) & np.isin(lab, outside)
    w_in, m_in = _local_mean(g, inner, 2.0)
    w_out, m_out = _local_mean(g, flooded, 2.0)
    with np.errstate(invalid="ignore"):
        closer = np.abs(g - m_in) < np.abs(g - m_out)
    target = inner | (wall & bright & near & ((w_out < 0.05) | ((w_in >= 0.05) & closer)))
    return ndimage.binary_opening(target, np.ones((2, 2), bool))


def _local_mean(image: np.ndarray, where: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian weight of the pixels ``where`` about each pixel and their weighted mean there (normalised
    convolution; NaN where none reach)."""
    from scipy.ndimage import gaussian_filter

    weight = where.astype(np.float64)
    num = gaussian_filter(image * weight, sigma, mode="constant")
    den = gaussian_filter(weight, sigma, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return den, np.where(den > 1e-6, num / np.where(den > 1e-6, den, 1.0), np.nan)
