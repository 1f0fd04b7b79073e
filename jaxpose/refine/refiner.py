"""From a few pose hypotheses (a classifier's top-k labels) to one continuous 6-DoF pose, with a confidence.

:class:`Refiner` holds what does not change from image to image: the model's edge samples, a renderer for depth
(visibility and silhouettes) and the compiled solver. :meth:`Refiner.refine` runs, for one image:

1. its edges (:func:`~jaxpose.refine.features.image_edges`); no target seen -> a flagged, non-converged answer;
2. each start put on the ray through the target's image centroid, keeping its range (off-centre targets get
   their x and y), and turned by the same small rotation (a label's attitude is the one seen on the boresight);
3. stages of Levenberg-Marquardt (:mod:`~jaxpose.refine.solver`) at falling Cauchy scales, every hypothesis at
   once, with a depth render of each current estimate between stages telling which edges are hidden;
4. a render-and-compare score for each result, silhouette IoU x (1 - capped chamfer) x the normalised
   cross-correlation of render and image (0..1; the correlation tells a box's faces apart, which the outline
   cannot); on a noisy image, where silhouettes and edges are what the noise blurs, the render's agreement with
   the image pixel by pixel instead (:func:`_appearance`): the best is the answer and its score the confidence;
5. when even the best score is weak (below ``retry_below``), the best fit turned by each of the cube's 23
   rotations in the body frame is refined as well (a weak fit is often the right outline with the wrong face
   forward, for a box-like target) and kept if it scores :data:`SWITCH_MARGIN` higher;
6. when the best score is still weak (below ``search_below``: the starts missed the target's attitude), a
   classifier-free search (:meth:`Refiner._search`): the lit silhouettes of 4800 attitudes, each at the range
   and on the ray that match the image's area and centroid, two local steps about the best 192, the best 192
   rendered and scored, and the best 48 refined (the best three of them by score after the first stage); kept
   on the same margin;
7. a fallback's answer is refined once more from where it ended;
8. on a noisy image the answer is last aligned to the pixels themselves (:meth:`Refiner._polish`,
   Levenberg-Marquardt on the smoothed residual): the edges that steer the solver are what the noise blurs, and
   a dim target's fit drifts along them by several degrees where its pixels still tell.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from jaxpose.pose import so3
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.refine.features import (
    ImageEdges,
    _box,
    foreground_threshold,
    image_edges,
    look,
    observed,
    observed_variance,
    render_level,
)
from jaxpose.refine.solver import solve_many

__all__ = [
    "DEFAULT_STAGES",
    "MAX_RANGE_REACHES",
    "Refinement",
    "Refiner",
    "intensities",
    "refine",
    "starts_from_labels",
]

#: (Cauchy scale in pixels, iterations) of each stage; visibility is refreshed before each.
DEFAULT_STAGES = ((3.0, 6), (2.0, 5), (1.0, 5), (0.7, 5), (0.5, 5))
#: The global search's attitudes (300 Thomson directions x 16 rolls: 4800, about 12 deg apart), the factor by
#: which its silhouettes' resolution is divided, how many it renders in full (shortlist) and refines (keep).
#: The truth's nearest grid attitude ranks 30-300th by silhouette alone on paper-scale flight-1k's failures:
#: hence wide local steps and a long shortlist. On those 60 images (experiments/search_sweep.py on commit
#: 4f3009f's records, the search alone), 24 seeds / 64 / 8 found 4 within 2 deg, 96 / 64 / 64 22,
#: 192 / 192 / 48 32, 192 / 256 / 64 32.
SEARCH_GRID = (300, 16)
SEARCH_SHRINK = 3
SEARCH_KEEP = 48
SEARCH_SHORTLIST = 192
#: The search's local steps (deg) about the best silhouettes' attitudes, and how many distinct ones each turns.
SEARCH_STEPS = (10.0, 5.0)
SEARCH_SEEDS = 192
#: A fallback's answer replaces the one before only when it scores higher by this much (scores of good fits
#: vary by a few hundredths; a near-symmetric view's wrong twin must not win on that).
SWITCH_MARGIN = 0.02
#: Under noise, the share of the energy of render and image left unexplained (beyond the noise) that scores
#: as 1 / e (:func:`_appearance`): the truth turned by 1, 2, 3, 5 and 10 deg leaves median shares of 0.002, 0.007,
#: 0.012, 0.034 and 0.087 on 30 paper-scale gaussian-1 test images (experiments/appearance_scale.py), so 3 deg
#: scores about 0.9 (the flip retry's and the search's trigger), 5 deg about 0.7 and 10 deg about 0.4.
APPEARANCE_SCALE = 0.1
#: Under noise, the answer's last alignment to the pixels (:meth:`Refiner._polish`): the finite-difference steps
#: of its Jacobian (a turn in deg, a shift as a share of the range) and its most Levenberg-Marquardt steps.
POLISH_DELTA = (0.5, 0.005)
POLISH_ITERATIONS = 10
#: Extra blur (px) of render and image before their correlation is taken.
NCC_BLUR = 2.0
#: Edge points lifted from each render at most (evenly thinned beyond).
MAX_POINTS = 768
#: A result counts as converged when its score, its inlier share and its last step pass these.
CONVERGED = {"score": 0.8, "inliers": 0.5, "step": 2e-3}


@dataclass(frozen=True)
class Refinement:
    """The refined pose of one image: ``q`` (4,) wxyz, ``t`` (3,) m, ``score`` 0..1, ``converged``, and why not.

    ``hypotheses`` holds every start's result: ``q`` (K, 4), ``t`` (K, 3), ``score``, ``iou``, ``ncc``, ``chamfer``,
    ``inliers`` (K,) (NaN for starts that were skipped or dropped after the first stage); ``best`` is the index of
    the answer among them, -1 when there is none or when it came from a fallback. ``fit`` holds the answer's own
    ``iou``, ``ncc``, ``chamfer`` and ``inliers`` (what its score is made of), ``tried`` the fallbacks that ran
    (``"flips"``, ``"search"``, in order) and ``source`` where the answer came from (``"starts"`` or one of
    them)."""

    q: np.ndarray
    t: np.ndarray
    score: float
    converged: bool
    reason: str = ""
    best: int = -1
    hypotheses: dict = field(default_factory=dict, repr=False)
    fit: dict = field(default_factory=dict)
    tried: tuple = ()
    source: str = ""

    def as_record(self) -> dict:
        """A JSON-ready summary: the pose, score, flag and reason, the score's parts and the fallbacks."""
        return {
            "q": [float(x) for x in self.q],
            "t": [float(x) for x in self.t],
            "score": float(self.score),
            "converged": bool(self.converged),
            "reason": self.reason,
            "best": int(self.best),
            **{name: float(value) for name, value in self.fit.items()},
            "tried": list(self.tried),
            "source": self.source,
        }


#: A start whose target is further than this many model half-diagonals away is skipped (it would be a speck well
#: under a pixel, and the renderer's depth range would fail on it).
MAX_RANGE_REACHES = 1e4


def intensities(image) -> np.ndarray:
    """A grayscale image on the scale the refiner reads: ``uint8`` as it is (0..255), ``uint16`` as float64
    0..1 (divided by 65535), floats as float64 intensities 0..1. Anything else is refused, naming the fault: a float
    image outside 0..1 (a 0..255 float image is ambiguous: divide it by 255 or pass uint8), other integer types,
    booleans and complex values."""
    img = np.asarray(image)
    kind = img.dtype
    if kind == np.uint8:
        return img
    if kind == np.uint16:
        return img.astype(np.float64) / 65535.0
    if kind.kind == "f":
        f = img.astype(np.float64)
        if not np.all(np.isfinite(f)):
            raise ValueError("the image holds NaN or infinite pixels")
        lo, hi = (float(f.min()), float(f.max())) if f.size else (0.0, 0.0)
        if lo < -1e-6 or hi > 1.0 + 1e-6:
            raise ValueError(
                f"a float image must hold intensities in 0..1, this one spans {lo:g}..{hi:g} (for 0..255 values "
                "divide by 255 or pass uint8)"
            )
        return np.clip(f, 0.0, 1.0)
    raise ValueError(
        f"images are uint8 (0..255), uint16 (0..65535) or float (0..1); got {kind} (convert it to one of these)"
    )


def _starts(x, name: str, width: int) -> np.ndarray:
    """Starts ``x`` as a (K, width) float64 array: one (width,) start or K rows of width; any other layout (such
    as (width, K)) is refused rather than regrouped."""
    a = np.asarray(x)
    if a.size == 0:
        return np.zeros((0, width))
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must hold real numbers, got {a.dtype}")
    if a.shape == (width,):
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must be ({width},) or (K, {width}), got shape {a.shape}")
    return a.astype(np.float64)


def _failed(reason: str, k: int = 0) -> Refinement:
    nan4, nan3 = np.full(4, np.nan), np.full(3, np.nan)
    return Refinement(nan4, nan3, 0.0, False, reason, -1, {"q": np.full((k, 4), np.nan), "t": np.full((k, 3), np.nan)})


def _cube_rotations() -> np.ndarray:
    """The 23 rotations of the cube's symmetry group other than the identity (wxyz)."""
    from itertools import permutations, product

    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0 and not np.allclose(m, np.eye(3)):
                out.append(_matrix_quat(m))
    return np.array(out)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternions (K, 4) of the smallest rotations taking directions ``a`` (K, 3) onto ``b`` (K, 3)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    angle = np.arctan2(s, np.einsum("ki,ki->k", a, b))
    axis = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], [[1.0, 0.0, 0.0]])
    half = angle / 2
    return np.concatenate([np.cos(half)[:, None], axis * np.sin(half)[:, None]], axis=1)


def _ncc(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation of images ``a`` (K, H, W) with ``b`` (H, W) over masks ``where`` (K, H, W)."""
    n = np.maximum(where.sum(axis=(1, 2)), 1)
    ma = np.sum(a * where, axis=(1, 2)) / n
    mb = np.sum(b * where, axis=(1, 2)) / n
    da, db = (a - ma[:, None, None]) * where, (b - mb[:, None, None]) * where
    den = np.sqrt(np.sum(da * da, axis=(1, 2)) * np.sum(db * db, axis=(1, 2)))
    return np.where(den > 0, np.sum(da * db, axis=(1, 2)) / np.where(den > 0, den, 1.0), 0.0)


@functools.lru_cache(maxsize=16)
def _noise_weights(shape: tuple[int, int], smoothing: float) -> tuple[np.ndarray, np.ndarray]:
    """How much of a pixel's white noise variance the whole image keeps after scipy's Gaussian of ``smoothing`` px
    (its default reflecting border): the sum over smoothed pixels of each weight squared, as a row factor (H,)
    and a column factor (W,) (the filter is separable). In the interior their product is the kernel's sum of
    squares, about 1 / (4 pi s^2); near the border the reflection counts a pixel twice and keeps more."""
    from scipy.ndimage import gaussian_filter1d

    return tuple(np.sum(gaussian_filter1d(np.eye(n), smoothing, axis=0) ** 2, axis=0) for n in shape)


def _appearance(smooth: np.ndarray, noise: np.ndarray, feats: ImageEdges) -> np.ndarray:
    """How well each hypothesis explains the image, pixel by pixel, as the noisy sensor reads it (0..1):
    exp(-u / :data:`APPEARANCE_SCALE`), with u the share that :func:`_unexplained` gives (never clipped to 0:
    bad hypotheses keep their order, and one of them may be all an image has)."""
    return np.exp(-_unexplained(smooth, noise, feats) / APPEARANCE_SCALE)


def _unexplained(smooth: np.ndarray, noise: np.ndarray, feats: ImageEdges, signed: bool = False) -> np.ndarray:
    """The share of a noisy image that each hypothesis leaves unexplained (K,), 0 for a perfect fit (1 where
    neither image nor render shows anything). ``signed`` keeps a residual below the noise's expected one negative
    (for a search near the optimum, where every pose within the noise would otherwise tie at 0).

    ``smooth`` (K, H, W) are the renders read through :func:`~jaxpose.refine.features.observed` and smoothed as the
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


def _read(images: np.ndarray, sigma: float, smoothing: float, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Renders (K, H, W) uint8 as a sensor of white noise ``sigma`` reads them on average (K, H, W), and the squared
    residual a perfect fit would still leave against such an image once both are smoothed by ``smoothing`` px
    (K,), the noise power ``gain`` times what sigma predicts. A pixel's reading depends on its level alone: the
    256 levels are read once and looked up."""
    levels = np.arange(256) / 255.0
    rows, cols = _noise_weights(images.shape[1:], float(smoothing))
    noise = gain * np.einsum("r,krc,c->k", rows, observed_variance(levels, sigma)[images], cols)
    return observed(levels, sigma)[images], noise


def _score(rendered, feats: ImageEdges, chamfer: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render and compare: silhouette IoU, the normalised cross-correlation of the smoothed render with the
    smoothed image over both silhouettes, and the score IoU x (1 - capped chamfer) x max(NCC, 0); on a noisy
    image the score is :func:`_appearance` instead (IoU and NCC are still given)."""
    from scipy.ndimage import gaussian_filter

    masks, smooth, noise = rendered
    appearance = _appearance(smooth, noise, feats) if feats.sigma > 0 else None
    # blurred to the scale of faces (2 px more): which face is bright counts, sub-pixel texture does not. Only
    # the box around every silhouette matters, with a margin wider than the blur's reach
    blur = NCC_BLUR
    rows, cols = _box(masks.any(axis=0) | feats.mask, int(4 * blur) + 2)
    masks, smooth, image, mask = (
        masks[:, rows, cols],
        smooth[:, rows, cols],
        feats.smooth[rows, cols],
        feats.mask[rows, cols],
    )
    iou = _iou(masks, mask)
    ncc = _ncc(gaussian_filter(smooth, (0, blur, blur)), gaussian_filter(image, blur), masks | mask)
    if appearance is not None:
        return iou, ncc, appearance
    return iou, ncc, iou * (1.0 - np.clip(chamfer, 0, 1)) * np.maximum(ncc, 0.0)


def _in_view(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Which poses ``q`` (K, 4), ``t`` (K, 3) are finite with the target in front of the camera (K,)."""
    return np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(t), axis=1) & (t[:, 2] > 0)


def _better(a: dict, b: dict, margin: float = 0.0) -> dict:
    """Per hypothesis, ``a``'s result or ``b``'s where ``b`` scores more than ``margin`` higher (same keys, (K, ...)
    arrays)."""
    take = b["score"] > a["score"] + margin
    return {key: np.where(take.reshape((-1,) + (1,) * (a[key].ndim - 1)), b[key], a[key]) for key in a}


def _mask_moments(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas (K,) in pixels and centroids (K, 2) ``(u, v)`` of masks (K, H, W) (NaN for an empty mask)."""
    area = masks.sum(axis=(1, 2)).astype(np.float64)
    u = masks.sum(axis=1) @ np.arange(masks.shape[2], dtype=np.float64)
    v = masks.sum(axis=2) @ np.arange(masks.shape[1], dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return area, np.stack([u, v], axis=1) / area[:, None]


def _distinct(q: np.ndarray, value: np.ndarray, n: int, degrees: float) -> np.ndarray:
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


def _level(level: float) -> np.uint8:
    """A foreground level (0..1) on the 0..255 scale of rendered images."""
    return np.uint8(min(255, int(255 * level)))


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over union of masks ``a`` (K, H, W) with ``b`` (H, W)."""
    return np.sum(a & b, axis=(1, 2)) / np.maximum(np.sum(a | b, axis=(1, 2)), 1)


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    from jaxpose.render.gl import quat_to_matrix_np

    return quat_to_matrix_np(q)


def _matrix_quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()[..., [3, 0, 1, 2]]
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def starts_from_labels(q_label, range_label, centroid, camera: Camera = PAPER_CAMERA, centre=(0.0, 0.0, 0.0)):
    """Starting poses from label attitudes ``q_label`` (K, 4) and ranges (K,) for a target whose image centroid
    is ``centroid`` ``(u, v)``: the label's pose (target on the boresight at its range, ``centre`` of the model
    there) is turned about the camera centre onto the centroid's ray. Returns ``q0`` (K, 4), ``t0`` (K, 3)."""
    q_label = np.atleast_2d(np.asarray(q_label, np.float64))
    r = np.broadcast_to(np.asarray(range_label, np.float64), (len(q_label),))
    u, v = np.asarray(centroid, np.float64)
    ray = np.broadcast_to([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0], (len(q_label), 3))
    turn = jnp.asarray(_rotation_between(np.broadcast_to([0.0, 0.0, 1.0], ray.shape), ray))
    t_label = np.stack([np.zeros_like(r), np.zeros_like(r), r], axis=1)
    t_label = t_label - np.einsum("kij,j->ki", _quat_matrix(q_label), np.asarray(centre, np.float64))
    q0 = np.asarray(so3.multiply(turn, jnp.asarray(q_label)), np.float64)
    t0 = np.asarray(so3.rotate(turn, jnp.asarray(t_label)), np.float64)
    return q0, t0


_CUBE_ROTATIONS = _cube_rotations()


class Refiner:
    """Refines poses of one model seen by one camera; reuse it across images (it compiles once per shape).

    ``renderer`` is a :class:`~jaxpose.render.Renderer` of the same model and camera (made here when not given,
    with ``lighting``: the images' lighting, 4x MSAA as the datasets are rendered); ``stages`` the solver's
    schedule (:data:`DEFAULT_STAGES`); ``max_points`` the edge points lifted from each render; ``keep`` how many
    hypotheses go on after the first stage (the best by score); ``retry_below`` the score under which the flip
    retry runs, ``search_below`` the score under which the global search runs after it (None: never)."""

    def __init__(
        self,
        model,
        camera: Camera = PAPER_CAMERA,
        *,
        lighting=None,
        renderer=None,
        stages=DEFAULT_STAGES,
        max_points: int = MAX_POINTS,
        keep: int = 3,
        retry_below: float | None = 0.9,
        search_below: float | None = 0.9,
    ):
        if renderer is None:
            from jaxpose.render import Lighting, Renderer

            renderer = Renderer(model, camera, lighting=Lighting() if lighting is None else lighting, samples=4)
        if renderer.camera != camera:
            raise ValueError(f"the renderer's camera {renderer.camera} is not the refiner's {camera}")
        stages = tuple((float(s), int(n)) for s, n in stages)
        if not stages or any(not (s > 0 and n >= 1) for s, n in stages):
            raise ValueError(f"stages must be (scale > 0 px, iterations >= 1) pairs, got {stages!r}")
        if not (isinstance(max_points, int) and max_points >= 16):
            raise ValueError(f"max_points must be an integer >= 16, got {max_points!r}")
        self.model, self.camera, self.renderer, self.stages = model, camera, renderer, stages
        self.max_points, self.keep = max_points, max(1, int(keep))
        self.retry_below, self.search_below = retry_below, search_below
        lo, hi = np.asarray(model.bounds, np.float64)
        self.centre = (lo + hi) / 2
        self._reach = float(np.linalg.norm(hi - lo) / 2)  # the model's half-diagonal about its centre (m)
        self._table = None  # the search's attitudes and their silhouettes' sizes, made when first needed
        self._cam = (camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ----------------------------------------------------------------------------------------------------------
    def edge_points(self, q: np.ndarray, t: np.ndarray, like: ImageEdges | None = None):
        """Render each pose (K, 4), (K, 3) and lift the rendered image's edges onto the model with the depth pass:
        body-frame points (K, M, 3), their gradient directions (K, M, 2), weights (K, M), and the rendered
        (foregrounds, smoothed images) (K, H, W) with the noise a perfect fit would leave (K,). The renders are
        looked at as the image ``like`` was (its smoothing, foreground level, noise and edge kind, see
        :meth:`_views`); a clean image's by default."""
        k, m = len(q), self.max_points
        found, rendered = self._views(q, t, like)
        # each edge pixel's nearest surface within a pixel: an outline's pixel may fall just off its own surface
        depth = self.renderer.depth_at(q, t, [(e.rows, e.cols) for e in found], reach=1)
        R = _quat_matrix(q)
        cam = self.camera
        P = np.zeros((k, m, 3))
        n0 = np.zeros((k, m, 2))
        w0 = np.zeros((k, m))
        for i, e in enumerate(found):
            z = depth[i]
            ok = np.flatnonzero(np.isfinite(z))
            if len(ok) > m:
                ok = ok[np.linspace(0, len(ok) - 1, m).round().astype(int)]
            zz = z[ok]
            X = np.stack([(e.u[ok] - cam.cx) / cam.fx * zz, (e.v[ok] - cam.cy) / cam.fy * zz, zz], axis=1)
            P[i, : len(ok)] = (X - t[i]) @ R[i]  # R^T (X - t), row-wise
            n0[i, : len(ok)] = np.stack([np.cos(e.angle[ok]), np.sin(e.angle[ok])], axis=1)
            w0[i, : len(ok)] = 1.0
        return P, n0, w0, rendered

    def _views(self, q: np.ndarray, t: np.ndarray, like: ImageEdges | None = None, edges: bool = True):
        """Render each pose and find its edges as the image ``like``'s were: the edges, and (foregrounds,
        smoothed, noise: the squared residual a perfect fit leaves against the noisy image). Under the image's noise
        each render is first read as that sensor would on average
        (:func:`~jaxpose.refine.features.observed`), smoothed by the image's Gaussian and cut at its foreground
        level; where the image's edges are its foreground's outline, the renders' are theirs. Without ``edges``
        the edges are left empty (all that a score needs is the rest)."""
        smoothing, level, sigma, wider, outline, gain = (
            (0.7, 0.02, 0.0, None, False, 1.0)
            if like is None
            else (like.smoothing, like.level, like.sigma, like.mask_smoothing, like.outline, like.noise_gain)
        )
        images, noise = self.renderer.render(q, t), np.zeros(len(q))
        if sigma > 0:
            images, noise = _read(images, sigma, smoothing, gain)
        smooth, masks, found = np.empty(images.shape), np.empty(images.shape, bool), []
        for i, image in enumerate(images):
            e, masks[i] = look(image, smoothing, level, wider, outline, edges=edges)
            smooth[i] = e.smooth
            found.append(e)
        return found, (masks, smooth, noise)

    def refine(self, image, q0, t0, *, recentre: bool = True, features: ImageEdges | None = None) -> Refinement:
        """Refine ``K`` starts ``q0`` (K, 4) wxyz, ``t0`` (K, 3) m against one grayscale ``image`` (H, W).

        With ``recentre`` each start is first moved onto the target's image centroid (keeping its range)."""
        cam = self.camera
        img = intensities(image)
        if img.shape != (cam.height, cam.width):
            raise ValueError(f"image must be ({cam.height}, {cam.width}) for this camera, got shape {img.shape}")
        q0, t0 = _starts(q0, "q0", 4), _starts(t0, "t0", 3)
        if len(q0) != len(t0):
            raise ValueError(f"q0 and t0 must hold the same number of hypotheses, got {len(q0)} and {len(t0)}")
        if len(q0) == 0:
            raise ValueError("refine needs at least one hypothesis (q0 (K, 4), t0 (K, 3) with K >= 1), got none")
        with np.errstate(over="ignore", invalid="ignore"):
            norm = np.linalg.norm(q0, axis=1)
            far = np.linalg.norm(t0, axis=1) > MAX_RANGE_REACHES * self._reach
        ok = _in_view(q0, t0) & (norm > 1e-9) & (norm < 1e9) & ~far
        if not ok.any():
            return _failed(
                "no usable hypothesis: every start has NaN, a zero or absurd quaternion, or the target behind the "
                f"camera or more than {MAX_RANGE_REACHES:g} model half-diagonals away",
                len(q0),
            )
        feats = image_edges(img) if features is None else features
        if not feats.found:
            return _failed("no target found in the image (no foreground or too few edges)", len(q0))
        qs, ts = q0[ok] / np.linalg.norm(q0[ok], axis=1, keepdims=True), t0[ok]
        if recentre:
            # turn each start about the camera centre until its model centre lies on the centroid's ray: the
            # image it predicts shifts across the sensor and stays otherwise the same
            centre = np.einsum("kij,j->ki", _quat_matrix(qs), self.centre) + ts
            u, v = feats.centroid
            ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
            turn = jnp.asarray(_rotation_between(centre, np.broadcast_to(ray, centre.shape)))
            qs = np.asarray(so3.multiply(turn, jnp.asarray(qs)), np.float64)
            ts = np.asarray(so3.rotate(turn, jnp.asarray(ts)), np.float64)
        origin, table = feats.table()
        lookup = (jnp.asarray(origin), jnp.asarray(table))
        res = self._pass(qs, ts, feats, lookup)
        index = np.flatnonzero(ok)[res["alive"]]
        tried, source = [], "starts"
        if self.retry_below is not None and np.max(res["score"]) < self.retry_below:
            # a weak best fit is often the right outline with the wrong face forward: try the best fit turned by
            # each of the cube's 23 rotations in the body frame (flips by 90 and 180 degrees about its axes)
            j = int(np.argmax(res["score"]))
            flips = so3.multiply(jnp.asarray(res["q"][j])[None], jnp.asarray(_CUBE_ROTATIONS))
            flips = np.asarray(flips, np.float64)
            centre_cam = _quat_matrix(res["q"][j : j + 1])[0] @ self.centre + res["t"][j]
            t_flip = self._centred_at(flips, centre_cam)  # the same model centre
            more = self._pass(flips, t_flip, feats, lookup)
            tried.append("flips")
            if np.max(more["score"]) > np.max(res["score"]) + SWITCH_MARGIN:
                res, index, source = more, np.full(len(more["score"]), -1), "flips"
        if self.search_below is not None and np.max(res["score"]) < self.search_below:
            more = self._search(res, feats, lookup)
            tried.append("search")
            if np.max(more["score"]) > np.max(res["score"]) + SWITCH_MARGIN:
                res, index, source = more, np.full(len(more["score"]), -1), "search"
        if index[0] < 0:
            # a fallback's answer started far from where it ended: refined once more from there, its edges are
            # lifted at the right pose from the first stage on
            j = int(np.argmax(res["score"]))
            again = self._pass(res["q"][j : j + 1], res["t"][j : j + 1], feats, lookup)
            if again["score"][0] >= res["score"][j]:
                res = {key: (value[j : j + 1] if key == "alive" else again[key]) for key, value in res.items()}
                index = index[:1]
        if feats.sigma > 0:
            res = self._polish(res, int(np.argmax(res["score"])), feats)
        score, inliers, last = res["score"], res["inliers"], res["last"]
        best = int(np.argmax(score))
        converged = (
            score[best] >= CONVERGED["score"]
            and inliers[best] >= CONVERGED["inliers"]
            and last[best] <= CONVERGED["step"]
        )
        reason = "" if converged else "the best fit is weak (low score or inlier share) or still moving"
        k = len(q0)
        hyp = {name: np.full(k, np.nan) for name in ("score", "iou", "ncc", "chamfer", "inliers", "cost")}
        hyp["q"], hyp["t"] = np.full((k, 4), np.nan), np.full((k, 3), np.nan)
        if index[0] >= 0:  # the answer is one of the given starts' results (not a flip of one)
            for name in ("score", "iou", "ncc", "chamfer", "inliers", "cost", "q", "t"):
                hyp[name][index] = res[name]
        fit = {name: float(res[name][best]) for name in ("iou", "ncc", "chamfer", "inliers")}
        return Refinement(
            res["q"][best],
            res["t"][best],
            float(score[best]),
            bool(converged),
            reason,
            int(index[best]),
            hyp,
            fit,
            tuple(tried),
            source,
        )

    def blind_start(self, feats: ImageEdges) -> tuple[np.ndarray, np.ndarray]:
        """One start ``q0`` (1, 4), ``t0`` (1, 3) for an image of edges ``feats`` (:func:`image_edges`) with no
        classifier: the model unturned with its centre on the ray through the target's image centroid, at the range
        where a sphere of its half-diagonal covers the foreground's area (the image centre at 10 half-diagonals
        when no target is found)."""
        cam = self.camera
        area = float(feats.mask.sum()) if feats.found else 0.0
        if area > 0:
            uv = np.asarray(feats.centroid, np.float64)
            rng = self._reach * np.sqrt(np.pi * cam.fx * cam.fy / area)
        else:
            uv, rng = np.array([cam.cx, cam.cy]), 10.0 * self._reach
        q = np.array([[1.0, 0.0, 0.0, 0.0]])
        return self._aimed(q, np.array([rng]), uv[None])

    def refine_many(self, images, q0, t0, *, recentre: bool = True, progress: bool = False) -> list[Refinement]:
        """:meth:`refine` of each image ``(N, H, W)`` with its own starts ``q0`` (N, K, 4), ``t0`` (N, K, 3), with a
        progress bar; one bad image gives its flagged result, the others go on. For a whole dataset split, with
        worker processes and resumable records, see :func:`jaxpose.learn.refined.refine_split`."""
        from jaxpose._progress import progress_bar

        images, q0, t0 = np.asarray(images), np.asarray(q0, np.float64), np.asarray(t0, np.float64)
        if images.ndim != 3 or q0.shape[:1] != (len(images),) or t0.shape[:1] != (len(images),):
            raise ValueError(
                f"refine_many needs images (N, H, W) and starts (N, K, 4), (N, K, 3), got {images.shape}, "
                f"{q0.shape}, {t0.shape}"
            )
        bar = progress_bar(progress, total=len(images), unit="img", desc="refine")
        out = []
        for image, q, t in zip(images, q0, t0, strict=True):
            out.append(self.refine(image, q, t, recentre=recentre))
            bar.update(1)
        bar.close()
        return out

    def _reads(self, q: np.ndarray, t: np.ndarray, feats: ImageEdges) -> tuple[np.ndarray, np.ndarray]:
        """Poses ``q`` (K, 4), ``t`` (K, 3) rendered, read as the noisy sensor of ``feats`` would and smoothed as its
        image was (K, H, W), with the noise a perfect fit would leave (K,): :meth:`_views` without foregrounds."""
        from scipy.ndimage import gaussian_filter

        images, noise = _read(self.renderer.render(q, t), feats.sigma, feats.smoothing, feats.noise_gain)
        return gaussian_filter(images, (0, feats.smoothing, feats.smoothing)), noise

    def _moved(self, q: np.ndarray, t: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose ``q`` (4,), ``t`` (3,) moved by each row of ``steps`` (K, 6): a turn (rotation vector, rad, camera
        axes) about the model's centre, then a shift of that centre (m, camera axes)."""
        turns = np.asarray(so3.from_rotvec(jnp.asarray(steps[:, :3])), np.float64)
        qs = np.asarray(so3.multiply(jnp.asarray(turns), jnp.asarray(q)[None]), np.float64)
        return qs, self._centred_at(qs, _quat_matrix(q[None])[0] @ self.centre + t + steps[:, 3:])

    def _polish(self, res: dict, best: int, feats: ImageEdges) -> dict:
        """A noisy image's answer ``res[...][best]`` aligned to the image's pixels: Levenberg-Marquardt on the
        residual of the smoothed image and the smoothed reading of the render, over 6-DoF increments (a turn about
        the model's centre and a shift of it, camera axes) whose Jacobian is taken by finite differences (one
        render per axis: :data:`POLISH_DELTA`), at most :data:`POLISH_ITERATIONS` steps. The edges that steer the
        solver are what the noise blurs, and a dim target's fit drifts along them where its pixels still tell.
        The aligned pose is kept only if it scores at least as high; it is scored again (IoU and NCC too), while
        the solver's statistics stay the fit's."""
        q, t = res["q"][best].copy(), res["t"][best].copy()
        image = feats.smooth.reshape(-1)
        delta = np.array([np.deg2rad(POLISH_DELTA[0])] * 3 + [POLISH_DELTA[1] * t[2]] * 3)
        smooth, _ = self._reads(q[None], t[None], feats)
        r0 = smooth[0].reshape(-1) - image
        cost, damping = float(r0 @ r0), 1e-3
        for _ in range(POLISH_ITERATIONS):
            shifted, _ = self._reads(*self._moved(q, t, np.diag(delta)), feats)
            J = (shifted.reshape(6, -1) - (r0 + image)[None]).T  # per unit of each axis' delta (N, 6)
            A, g = J.T @ J, J.T @ r0
            if not np.any(A):
                break
            while damping < 1e6:
                step = -np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), g)
                q1, t1 = (x[0] for x in self._moved(q, t, (step * delta)[None]))
                smooth, _ = self._reads(q1[None], t1[None], feats)
                r1 = smooth[0].reshape(-1) - image
                if float(r1 @ r1) < cost:
                    q, t, r0, cost, damping = q1, t1, r1, float(r1 @ r1), max(damping / 10.0, 1e-6)
                    break
                damping *= 10.0
            else:
                break
            if np.max(np.abs(step)) < 0.05:  # a twentieth of the finite-difference step: settled
                break
        _, rendered = self._views(q[None], t[None], feats, edges=False)
        iou, ncc, score = _score(rendered, feats, res["chamfer"][best : best + 1])
        if not score[0] >= res["score"][best]:
            return res
        out = {key: value.copy() for key, value in res.items()}
        out["q"][best], out["t"][best] = q, t
        out["score"][best], out["iou"][best], out["ncc"][best] = score[0], iou[0], ncc[0]
        return out

    def _search(self, res: dict, feats: ImageEdges, lookup) -> dict:
        """No start found the target: a classifier-free search over the lit silhouettes of :data:`SEARCH_GRID`'s
        attitudes, drawn at a :data:`SEARCH_SHRINK`-th of the resolution without shadows.

        1. Each attitude is put at the range and on the ray that give its lit silhouette the image's area and
           centroid (from :meth:`_search_table`), drawn, and compared with the image's foreground by the IoU of
           its lit parts.
        2. For each step of :data:`SEARCH_STEPS`, the best :data:`SEARCH_SEEDS` distinct attitudes are turned by
           that angle about the camera's three axes, both ways, and compared too.
        3. The best :data:`SEARCH_SHORTLIST` distinct attitudes are rendered in full and scored, and the best
           :data:`SEARCH_KEEP` distinct ones by score are refined."""

        att, area_ref, offset_ref, r_ref = self._search_table()
        k = SEARCH_SHRINK
        c_img = np.asarray(feats.centroid, np.float64)
        mask = feats.mask[k // 2 :: k, k // 2 :: k][: self.camera.height // k, : self.camera.width // k]
        a_img = max(float(mask.sum()) * k * k, 1.0)
        level = _level(render_level(feats.level, feats.sigma))

        def fit_of(q, rng, aim):
            """The IoU of the lit parts (what the image can show) with the image's foreground. (Weighting it by the
            shading's correlation, as the full score does, was tried: it did worse on paper-scale flight-1k.)"""
            return _iou(self.renderer.preview(*self._aimed(q, rng, aim), shrink=k) > level, mask)

        rng = np.maximum(r_ref * np.sqrt(area_ref / a_img), 1.5 * self._reach)
        aim = c_img - offset_ref * (r_ref / rng)[:, None]
        q_all, r_all, aim_all = att, rng, aim
        fit = fit_of(att, rng, aim)
        for step in SEARCH_STEPS:
            seeds = _distinct(q_all, fit, SEARCH_SEEDS, 2.0 * step)
            turns = so3.from_rotvec(jnp.asarray(np.concatenate([np.eye(3), -np.eye(3)]) * np.deg2rad(step)))
            q_new = np.asarray(so3.multiply(turns[None], jnp.asarray(q_all[seeds])[:, None]), np.float64)
            q_new = q_new.reshape(-1, 4)
            r_new, aim_new = np.repeat(r_all[seeds], len(turns)), np.repeat(aim_all[seeds], len(turns), axis=0)
            q_all, r_all = np.concatenate([q_all, q_new]), np.concatenate([r_all, r_new])
            aim_all, fit = np.concatenate([aim_all, aim_new]), np.concatenate([fit, fit_of(q_new, r_new, aim_new)])
        pick = _distinct(q_all, fit, SEARCH_SHORTLIST, 4.0)  # the outline alone ranks poorly: shortlist
        q, t = self._aimed(q_all[pick], r_all[pick], aim_all[pick])
        _, rendered = self._views(q, t, feats, edges=False)
        _, _, score = _score(rendered, feats, np.zeros(len(pick)))
        keep = _distinct(q, score, SEARCH_KEEP, 10.0)
        return self._pass(q[keep], t[keep], feats, lookup)

    def _search_table(self):
        """The search's attitudes (N, 4) and, for each, its lit silhouette's area (px) and centroid offset from the
        principal point (N, 2) px with the model's centre on the boresight at the reference range (m, also
        returned); drawn once per refiner at a :data:`SEARCH_SHRINK`-th of the resolution."""
        if self._table is None:
            from jaxpose.pose.posegrid import PoseGrid

            cam, k = self.camera, SEARCH_SHRINK
            att = np.asarray(PoseGrid((1.0,), *SEARCH_GRID).attitudes(), np.float64)
            r_ref = self._reach / (0.5 * (cam.width / 2) / cam.fx)  # the model about half the image wide
            centre = np.broadcast_to([cam.cx, cam.cy], (len(att), 2))
            lit = self.renderer.preview(*self._aimed(att, np.full(len(att), r_ref), centre), shrink=k) > _level(
                foreground_threshold(0.0, 1.0)
            )
            area, centroid = _mask_moments(lit)
            centroid = (centroid + 0.5) * k - 0.5  # block centres in the camera's pixels
            offset = np.where(area[:, None] > 0, centroid - centre, 0.0)
            self._table = (att, np.maximum(area, 1.0) * k * k, offset, r_ref)
        return self._table

    def _aimed(self, q: np.ndarray, rng: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses of attitudes ``q`` (K, 4) with the model's centre at range ``rng`` (K,) on the rays through
        pixels ``uv`` (K, 2)."""
        cam = self.camera
        ray = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], axis=1)
        ray *= (rng / np.linalg.norm(ray, axis=1))[:, None]
        return q, self._centred_at(q, ray)

    def _centred_at(self, q: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """The translations (K, 3) that put the model's centre at camera-frame points ``centre`` ((K, 3) or (3,))
        under attitudes ``q`` (K, 4)."""
        return centre - np.einsum("kij,j->ki", _quat_matrix(q), self.centre)

    def _pass(self, qs: np.ndarray, ts: np.ndarray, feats: ImageEdges, lookup) -> dict:
        """The staged solve of starts ``qs``, ``ts`` and the render-and-compare score of what survives.

        Guarded by the score: each stage's result is rendered anyway (the next stage lifts its edges from that
        render), so it is scored too, and a hypothesis whose final score falls :data:`SWITCH_MARGIN` or more below
        its best stage's answers with that stage's pose. On a narrow basin the edge objective can pull a fit off
        the target in a late stage (scores such as 0.89, then 0.00, then 0.71 from one stage to the next)."""
        alive = np.arange(len(qs))  # hypotheses still refined: after the first stage, the best `keep` by score
        q, t, out, kept = np.array(qs, np.float64), np.array(ts, np.float64), None, None
        for stage, (scale, iterations) in enumerate(self.stages):
            P, n0, w0, rendered = self.edge_points(q[alive], t[alive], feats)
            if out is not None:
                scored = self._result(q[alive], t[alive], out, rendered, feats)
                kept = scored if kept is None else _better(kept, scored)
                if stage == 1 and len(alive) > self.keep:
                    pick = np.sort(np.argsort(-scored["score"], kind="stable")[: self.keep])
                    alive, P, n0, w0 = alive[pick], P[pick], n0[pick], w0[pick]
                    kept = {key: value[pick] for key, value in kept.items()}
            pts = (jnp.asarray(P), jnp.asarray(n0), jnp.asarray(w0))
            R = jnp.asarray(_quat_matrix(q[alive]))
            out = solve_many(R, jnp.asarray(t[alive]), pts, lookup, self._cam, scale, iterations)
            q[alive] = _matrix_quat(np.asarray(out[0], np.float64))
            t[alive] = np.asarray(out[1], np.float64)
        fine = _in_view(q[alive], t[alive])
        # render and compare: the silhouette of each result, found as the image's was, against the image's
        _, rendered = self._views(
            np.where(fine[:, None], q[alive], [1.0, 0, 0, 0]),
            np.where(fine[:, None], t[alive], [0, 0, 10.0]),
            feats,
            edges=False,
        )
        final = self._result(q[alive], t[alive], out, rendered, feats)
        return {"alive": alive, **(final if kept is None else _better(final, kept, SWITCH_MARGIN))}

    @staticmethod
    def _result(q, t, out, rendered, feats: ImageEdges) -> dict:
        """One stage's poses ``q``, ``t`` (K, ...) with the solver's statistics ``out`` and their render's score
        (0 for a pose with NaN or behind the camera)."""
        _, _, cost, inliers, total, chamfer, last = (np.asarray(x, np.float64) for x in out)
        iou, ncc, score = _score(rendered, feats, chamfer)
        score = np.where(_in_view(q, t) & (total > 0), score, 0.0)
        return {
            "q": q,
            "t": t,
            "score": score,
            "iou": iou,
            "chamfer": chamfer,
            "inliers": inliers,
            "cost": cost,
            "ncc": ncc,
            "last": last,
        }


def refine(image, model, camera: Camera = PAPER_CAMERA, q0=None, t0=None, **kwargs) -> Refinement:
    """One-shot :meth:`Refiner.refine` (builds and closes a :class:`Refiner`; keep one for many images).

    Without starts (``q0`` and ``t0`` None) it starts from the model unturned, centred on the target's image
    centroid at the range that gives it the image's foreground area; that weak start sends it on to the flip
    retry and the classifier-free global search."""
    with Refiner(model, camera) as r:
        if q0 is None and t0 is None:
            kwargs.setdefault("features", image_edges(intensities(image)))
            q0, t0 = r.blind_start(kwargs["features"])
        elif q0 is None or t0 is None:
            raise ValueError("give both q0 and t0, or neither (then the refiner starts blind)")
        return r.refine(image, q0, t0, **kwargs)
