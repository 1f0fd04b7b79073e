"""Every setting of the refinement, in one frozen, validated value: :class:`RefineConfig` and the configs it nests.

Pass a config to :class:`~jaxpose.refine.Refiner` (``Refiner(model, config=RefineConfig(keep=5))``); change one
field with :meth:`RefineConfig.replace` (``config.replace(search=SearchConfig(keep=64))``). Experiments, benches and
the report read their numbers from here; nothing patches a module global. Each field is documented where it is
declared; the measurements behind the defaults are cited there.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

__all__ = [
    "BackgroundConfig",
    "ConvergedConfig",
    "EdgeConfig",
    "FlipConfig",
    "LightingConfig",
    "PolishConfig",
    "RefineConfig",
    "ResponseConfig",
    "ScoreConfig",
    "SearchConfig",
]


def _positive(owner, *names: str, integer: bool = False, zero: bool = False) -> None:
    for name in names:
        value = getattr(owner, name)
        kind = int if integer else (int, float)
        ok = isinstance(value, kind) and not isinstance(value, bool) and math.isfinite(value)
        if not (ok and (value >= 0 if zero else value > 0)):
            what = "an integer" if integer else "a number"
            raise ValueError(f"{type(owner).__name__}.{name} must be {what} {'>= 0' if zero else '> 0'}, got {value!r}")


def _below(owner, name: str) -> None:
    value = getattr(owner, name)
    if value is not None and not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
        raise ValueError(f"{type(owner).__name__}.{name} must be a score in 0..1 or None (never), got {value!r}")


@dataclass(frozen=True)
class EdgeConfig:
    """How edges and the target's foreground are found, in the image and in every render of a hypothesis alike."""

    margin: int = 24  #: pixels around the target's box where the nearest-edge maps are filled
    windows: tuple[int, ...] = (64, 96, 128, 192, 256)  #: sides of the solver's square look-up windows
    min_edges: int = 8  #: edge pixels an image needs for a target to count as seen
    mask_widening: float = 2.25  #: noisy images: the foreground's Gaussian over the edges' (a dim face's region)
    max_smoothing: float = 8.0  #: noisy images: the widest the foreground's Gaussian gets (px)
    outline_smoothing: float = 1.0  #: the blur (px) of a foreground mask whose outline gives the edges
    outline_share: float = 0.25  #: noisy images with fewer ridge pixels than this share of the outline's use it

    def __post_init__(self):
        _positive(self, "margin", "min_edges", integer=True)
        _positive(self, "mask_widening", "max_smoothing", "outline_smoothing", "outline_share")
        if not self.windows or any(not (isinstance(s, int) and s >= 8) for s in self.windows):
            raise ValueError(f"EdgeConfig.windows must be window sides >= 8 px, got {self.windows!r}")
        object.__setattr__(self, "windows", tuple(sorted(self.windows)))


@dataclass(frozen=True)
class ScoreConfig:
    """The render-and-compare score (0..1) that ranks hypotheses and is the answer's confidence."""

    #: Extra blur (px) of render and image before their normalised cross-correlation is taken.
    ncc_blur: float = 2.0
    #: Under noise, the share of unexplained energy that scores 1 / e: the truth turned by 1, 2, 3, 5 and 10 deg
    #: leaves median shares 0.002, 0.007, 0.012, 0.034 and 0.087 on 30 paper-scale gaussian-1 images
    #: (experiments/appearance_scale.py), so 3 deg scores about 0.9, 5 deg 0.7 and 10 deg 0.4.
    appearance_scale: float = 0.1
    #: Clean images: whether the score weighs the shading's correlation (True: IoU x (1 - chamfer) x NCC, every
    #: committed result) or the geometry alone (False: IoU x (1 - chamfer), for images whose lighting the refiner
    #: does not know; experiments/domain_shift.py measures both).
    shading: bool = True

    def __post_init__(self):
        _positive(self, "ncc_blur", "appearance_scale")
        if not isinstance(self.shading, bool):
            raise ValueError(f"ScoreConfig.shading must be True or False, got {self.shading!r}")


@dataclass(frozen=True)
class LightingConfig:
    """Images whose lighting the refiner is not told: each hypothesis is rendered under the camera-frame sun,
    intensity and ambient that best explain the image at that hypothesis (:mod:`~jaxpose.refine.lighting`), so a
    look-alike twin is not preferred for matching an assumed sun, and the geometry decides between explanations.

    On experiments/domain_shift.py's 40 images under its ``sun`` condition (another sun, not told), from 10 deg
    seeds: mean E_R 0.68 deg and 98 % within 2 deg with the estimate, 120 deg and 12 % without (about 9 s an image
    instead of 2); on the renderer's own images 6.6 deg (among the first 16, a 180-deg twin, not converged) and 90 %
    instead of 0.45 deg and 98 %, so it is off by default (docs/domain-shift.md)."""

    #: Estimate the lighting (True), or render with the refiner's own (False: images of known lighting, such as
    #: the project's datasets, whose manifests record it; every committed result).
    estimate: bool = False
    directions: int = 48  #: candidate sun directions over the sphere, before the finer rings
    steps: tuple[float, ...] = (8.0, 3.0)  #: the rings (deg) tried about the best direction, in turn
    blur: float = 2.0  #: the Gaussian (px) shading and image are compared after
    ambient_ratio: float = 0.3  #: the ambient at most this share of the sun's intensity
    #: Directions (the best, then the next best of the first candidates) drawn again by the renderer with their
    #: shadows, which then choose among them (each costs a render with its own shadow map).
    finalists: int = 4
    sun_cap: float = 20.0  #: the sun's intensity at most this many times the mean light the target receives
    #: With a sun direction given (``Refiner.refine(..., sun=...)``, camera frame), the candidates are those within
    #: this angle (deg) of it.
    tolerance_deg: float = 10.0
    #: A fallback's answer (flip retry, global search) replaces the one before only if its geometry (silhouette
    #: IoU x (1 - chamfer)) is higher by at least this much: with the lighting fitted at each hypothesis, a box's
    #: look-alike twin (turned by 180 deg, its faces where the truth's are) matches the shading as well as the
    #: truth does, so the shading cannot choose between them and only a better fit of the geometry may.
    geometry_margin: float = 0.02
    #: An answer is not converged when another hypothesis the refinement found, more than ``rival_deg`` from it,
    #: scores within ``rival_margin`` of it: the image does not choose between them (its reason says so).
    rival_margin: float = 0.03
    rival_deg: float = 10.0
    #: The refiner's own lighting is tried first: a converged answer that scores at least this much under it is
    #: kept (the image is lit as the refiner assumes), and only other images get lightings of their own.
    trust: float = 0.9

    def __post_init__(self):
        if not isinstance(self.estimate, bool):
            raise ValueError(f"LightingConfig.estimate must be True or False, got {self.estimate!r}")
        _positive(self, "directions", integer=True)
        _positive(self, "finalists", integer=True, zero=True)
        _positive(self, "blur", "ambient_ratio", "sun_cap", "tolerance_deg")
        _positive(self, "geometry_margin", "rival_margin", zero=True)
        _positive(self, "rival_deg")
        _below(self, "trust")
        if any(not (isinstance(s, int | float) and 0 < s < 90) for s in self.steps):
            raise ValueError(f"LightingConfig.steps must be angles in (0, 90) deg, got {self.steps!r}")
        if self.tolerance_deg > 180:
            raise ValueError(f"LightingConfig.tolerance_deg must be at most 180, got {self.tolerance_deg!r}")


@dataclass(frozen=True)
class ResponseConfig:
    """A camera's response the refiner is not told: the image reads ``scale x render ** gamma`` (an exposure and a
    gamma curve, :mod:`~jaxpose.refine.response`). It is fitted to a noisy image (a camera's; a noise-free image is
    read as drawn) at the starts' best fit, and where it is not the identity every render is read through it and
    the image is refined again from the same starts.

    On experiments/domain_shift.py's 12-image ``camera`` condition (blur 0.8 px, gamma 0.8, noise 0.02, JPEG 75),
    from 10 deg seeds: see docs/domain-shift.md ("The camera's response fitted")."""

    estimate: bool = True  #: fit the response (False: the image is read as the renderer draws it)
    gamma: tuple[float, float] = (0.4, 2.5)  #: the gammas tried (a geometric grid of ``steps`` between these)
    steps: int = 41
    #: A fit within this of the identity (its gamma and scale within a factor 1 + ``tolerance``) is the identity: the
    #: image is refined as it is, with the same answers as without the fit.
    tolerance: float = 0.1
    #: ... and so is a fit that leaves more than this share of the identity's residual (it explains little).
    explains: float = 0.7
    #: The starts' best fit must cover the image's target this well (silhouette IoU) to fit a response at it.
    iou: float = 0.7
    #: Only under a noise up to this sigma (a camera's read noise is a few hundredths): under the paper's noisy sets'
    #: (sigma 0.1 to 0.32, white noise on the renderer's own images, whose curve is the identity) a curve fitted
    #: at a fit follows the noise (tests/test_refine.py's gaussian-1 images: 4 of 8 within 3 deg instead of 6).
    max_sigma: float = 0.05
    #: The curve is fitted again at the answer and the image refined once more; an answer converges only if the two
    #: answers agree within this (deg).
    agree_deg: float = 2.0

    def __post_init__(self):
        if not isinstance(self.estimate, bool):
            raise ValueError(f"ResponseConfig.estimate must be True or False, got {self.estimate!r}")
        lo, hi = self.gamma
        if not (0 < lo < 1 < hi < 10):
            raise ValueError(
                f"ResponseConfig.gamma must be (low, high) with 0 < low < 1 < high < 10, got {self.gamma!r}"
            )
        _positive(self, "steps", integer=True)
        _positive(self, "tolerance")
        _below(self, "explains")
        _below(self, "iou")
        _positive(self, "agree_deg", "max_sigma")


@dataclass(frozen=True)
class BackgroundConfig:
    """A sky that is not black (the Earth behind the target): the target is cut out of it near the starts before
    the refinement sees the image (:mod:`~jaxpose.refine.background`)."""

    #: ``"auto"``: cleared when the image holds bright pixels far from every start (on black space nothing is
    #: changed, bit for bit); ``"always"``; ``"never"`` (the image is taken as it is).
    mode: str = "auto"
    #: The target is looked for within the starts' silhouettes grown by this share of their size (plus
    #: ``margin`` px): a start 10 deg and 5 % off is inside.
    reach: float = 0.3
    margin: int = 6
    ring: int = 8  #: px of background about that region the background's histogram is first taken from
    #: ``"auto"`` clears when more than this share of the image's foreground lies far from every start (beyond a
    #: disk of twice the reach about it) and at least ``edge_pixels`` of that on the frame's edge (the Earth's
    #: disk crosses it; a target far from a poor start does not).
    stray: float = 0.05
    edge_pixels: int = 8
    #: The ways the target is cut out (:data:`~jaxpose.refine.background.METHODS`): the image is refined after
    #: each, and the best answer wins (a converged one first). A graph cut holds where clouds and oceans lie
    #: behind the target; the flood where the limb runs past it.
    methods: tuple[str, ...] = ("cut", "flood")
    #: With several methods, a converged answer counts as converged only if every method's answer lies within
    #: this angle (deg) of it: each cut is self-consistent, and a piece of cloud taken for the target can be fitted
    #: well, so disagreeing answers say the cut is in doubt.
    agree_deg: float = 3.0
    #: Whether the fallbacks (the flip retry, the global search) run on a cleared image. Off: the cut is right only
    #: near the starts, and on flight-1k-earth's first 40 images they replaced good but weak answers from the
    #: starts by 180-deg twins that fit the imperfect cut better (docs/domain-shift.md).
    fallbacks: bool = False
    #: On a cleared image an answer counts as converged only if it also scores this much (a cut that took a piece
    #: of cloud for the target can still be fitted to 0.8). On flight-1k-earth's first 40 images the converged
    #: answers within 2 deg scored 0.92-1.00 and the two 10-40 deg off 0.80-0.82; on experiments/domain_shift.py's
    #: ``earth``, every converged answer was within 5.5 deg, two of them under 0.85. None: no extra bar.
    converged_score: float | None = 0.85
    smoothing: float = 1.0  #: the Gaussian (px) the image is cut after
    #: The flood's walls: edges whose gradient (0..1 image, per px, after ``smoothing``) is at least this (or four
    #: times the noise's there).
    edge: float = 0.02
    #: The cut's smoothness: the cost (nats) of labelling two neighbours apart across no edge (the cost falls
    #: with their contrast, so the cut follows the target's outline).
    smoothness: float = 4.0
    #: The prior chance that a pixel on the starts' outline is the target's (0.05 at the reach, more inside).
    outline_prior: float = 0.5
    bins: int = 32  #: the intensity histograms' bins (target and background), over the square root of 0..1

    def __post_init__(self):
        if self.mode not in ("auto", "always", "never"):
            raise ValueError(f"BackgroundConfig.mode must be 'auto', 'always' or 'never', got {self.mode!r}")
        _positive(self, "reach", "stray", "smoothing", "smoothness", "edge", "agree_deg")
        methods = ("cut", "flood")
        if (
            not self.methods
            or any(m not in methods for m in self.methods)
            or len(set(self.methods)) < len(self.methods)
        ):
            raise ValueError(f"BackgroundConfig.methods must be distinct names of {methods}, got {self.methods!r}")
        object.__setattr__(self, "methods", tuple(self.methods))
        if not (isinstance(self.outline_prior, int | float) and 0.05 < self.outline_prior < 0.95):
            raise ValueError(f"BackgroundConfig.outline_prior must be in (0.05, 0.95), got {self.outline_prior!r}")
        _positive(self, "margin", "ring", "bins", "edge_pixels", integer=True)


@dataclass(frozen=True)
class FlipConfig:
    """The flip retry: a weak best fit is often the right outline with the wrong face forward; the best fit turned
    by each of the cube's 23 rotations in the body frame is refined too."""

    below: float | None = 0.9  #: runs when the best score is below this (None: never)

    def __post_init__(self):
        _below(self, "below")


@dataclass(frozen=True)
class SearchConfig:
    """The classifier-free global search over lit silhouettes, for when no start found the target.

    On paper-scale flight-1k's 60 worst images (experiments/search_sweep.py, the search alone), seeds / shortlist /
    keep of 24 / 64 / 8 found 4 within 2 deg, 96 / 64 / 64 found 22, 192 / 192 / 48 found 32, 192 / 256 / 64 32."""

    below: float | None = 0.9  #: runs when the best score after the flip retry is below this (None: never)
    directions: int = 300  #: Thomson directions of the search's attitudes
    rolls: int = 16  #: rolls about each (300 x 16: 4800 attitudes, about 12 deg apart)
    shrink: int = 3  #: the silhouettes' resolution is the camera's divided by this
    steps: tuple[float, ...] = (10.0, 5.0)  #: local steps (deg) about the best silhouettes' attitudes
    seeds: int = 192  #: distinct attitudes each local step turns
    shortlist: int = 192  #: distinct attitudes rendered in full and scored
    keep: int = 48  #: distinct attitudes refined

    def __post_init__(self):
        _below(self, "below")
        _positive(self, "directions", "rolls", "shrink", "seeds", "shortlist", "keep", integer=True)
        if any(not (isinstance(s, int | float) and s > 0) for s in self.steps):
            raise ValueError(f"SearchConfig.steps must be angles > 0 deg, got {self.steps!r}")


@dataclass(frozen=True)
class PolishConfig:
    """Noisy images only: the answer's last alignment to the pixels, Levenberg-Marquardt on the smoothed residual
    with a finite-difference Jacobian (one render per axis)."""

    turn_deg: float = 0.5  #: the finite-difference step of a turn (deg)
    shift: float = 0.005  #: the finite-difference step of a shift, as a share of the range
    iterations: int = 10  #: most Levenberg-Marquardt steps

    def __post_init__(self):
        _positive(self, "turn_deg", "shift")
        _positive(self, "iterations", integer=True, zero=True)


@dataclass(frozen=True)
class ConvergedConfig:
    """A result counts as converged when its score, its inlier share and its last step pass these."""

    score: float = 0.8  #: the render-and-compare score at least
    inliers: float = 0.5  #: the weighted share of edge points within 1 px of their edge at least
    step: float = 2e-3  #: the solver's last step (radians plus metres over range) at most

    def __post_init__(self):
        _positive(self, "score", "inliers", "step", zero=True)


#: (Cauchy scale in pixels, iterations) of each stage; visibility is refreshed before each.
DEFAULT_STAGES = ((3.0, 6), (2.0, 5), (1.0, 5), (0.7, 5), (0.5, 5))


@dataclass(frozen=True)
class RefineConfig:
    """All of a :class:`~jaxpose.refine.Refiner`'s settings. The defaults are what every committed result used."""

    stages: tuple[tuple[float, int], ...] = DEFAULT_STAGES  #: (Cauchy scale px, iterations) of each stage
    max_points: int = 768  #: edge points lifted from each render at most (evenly thinned beyond)
    keep: int = 3  #: hypotheses that go on after the first stage (the best by score)
    #: A fallback's answer replaces the one before only when it scores higher by this much (scores of good fits
    #: vary by a few hundredths; a near-symmetric view's wrong twin must not win on that).
    switch_margin: float = 0.02
    #: A start whose target is further than this many model half-diagonals away is skipped (a speck well under a
    #: pixel, and the renderer's depth range would fail on it).
    max_range_reaches: float = 1e4
    edges: EdgeConfig = field(default_factory=EdgeConfig)
    score: ScoreConfig = field(default_factory=ScoreConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    response: ResponseConfig = field(default_factory=ResponseConfig)
    flips: FlipConfig = field(default_factory=FlipConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    polish: PolishConfig = field(default_factory=PolishConfig)
    converged: ConvergedConfig = field(default_factory=ConvergedConfig)

    def __post_init__(self):
        try:
            stages = tuple((float(s), int(n)) for s, n in self.stages)
        except (TypeError, ValueError):
            stages = ()
        if not stages or any(not (s > 0 and n >= 1) for s, n in stages):
            raise ValueError(f"stages must be (scale > 0 px, iterations >= 1) pairs, got {self.stages!r}")
        object.__setattr__(self, "stages", stages)
        if not (isinstance(self.max_points, int) and self.max_points >= 16):
            raise ValueError(f"max_points must be an integer >= 16, got {self.max_points!r}")
        _positive(self, "keep", integer=True)
        _positive(self, "switch_margin", zero=True)
        _positive(self, "max_range_reaches")
        for name, kind in (("edges", EdgeConfig), ("score", ScoreConfig), ("lighting", LightingConfig)):
            _nested(self, name, kind)
        for name, kind in (("flips", FlipConfig), ("background", BackgroundConfig), ("response", ResponseConfig)):
            _nested(self, name, kind)
        for name, kind in (("search", SearchConfig), ("polish", PolishConfig), ("converged", ConvergedConfig)):
            _nested(self, name, kind)

    def replace(self, **fields) -> RefineConfig:
        """This config with ``fields`` changed (checked again)."""
        return dataclasses.replace(self, **fields)

    def without_fallbacks(self) -> RefineConfig:
        """This config with the flip retry and the global search turned off (quick checks only)."""
        return self.replace(flips=FlipConfig(below=None), search=dataclasses.replace(self.search, below=None))


def _nested(owner, name: str, kind: type) -> None:
    if not isinstance(getattr(owner, name), kind):
        raise ValueError(f"RefineConfig.{name} must be a {kind.__name__}, got {getattr(owner, name)!r}")
