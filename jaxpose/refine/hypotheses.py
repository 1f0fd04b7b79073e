"""The values that move through a refinement: :class:`Hypotheses` between its pieces, :class:`Refinement` out of it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from jaxpose.refine.score import geometry

__all__ = ["Hypotheses", "Refinement"]


@dataclass(frozen=True, eq=False)
class Hypotheses:
    """K pose hypotheses of one image and what the refinement measured of each, all numpy float64.

    ``q`` (K, 4) wxyz and ``t`` (K, 3) m; ``score`` (K,) the render-and-compare score 0..1 (0 for a pose that is
    not finite or is behind the camera), ``iou`` and ``ncc`` its silhouette overlap and shading correlation,
    ``chamfer`` the solver's capped mean edge distance (share of 3 px), ``inliers`` its weighted share of points
    within 1 px, ``cost`` its robust cost per unit weight, ``last`` the size of its last step (radians plus metres
    over range); ``start`` (K,) int: which of the refinement's given starts each came from (-1: from a fallback)."""

    q: np.ndarray
    t: np.ndarray
    score: np.ndarray
    iou: np.ndarray
    ncc: np.ndarray
    chamfer: np.ndarray
    inliers: np.ndarray
    cost: np.ndarray
    last: np.ndarray
    start: np.ndarray

    def __len__(self) -> int:
        return len(self.score)

    @property
    def best(self) -> int:
        """The index of the highest score (the first of equals)."""
        return int(np.argmax(self.score))

    @property
    def geometry(self) -> np.ndarray:
        """The score's geometric part (K,): silhouette IoU x (1 - capped chamfer), whatever the lighting."""
        return geometry(self.iou, self.chamfer)

    @property
    def top(self) -> float:
        """The highest score."""
        return float(np.max(self.score))

    def take(self, index) -> Hypotheses:
        """The hypotheses at ``index`` (indices or a slice), in that order."""
        return Hypotheses(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)})

    def replace(self, **fields) -> Hypotheses:
        """These hypotheses with whole fields replaced."""
        return dataclasses.replace(self, **fields)

    def at(self, i: int, **values) -> Hypotheses:
        """These hypotheses with hypothesis ``i``'s fields set to ``values`` (copies; the originals stand)."""
        out = {}
        for name, value in values.items():
            column = getattr(self, name).copy()
            column[i] = value
            out[name] = column
        return self.replace(**out)

    def better(self, other: Hypotheses, margin: float = 0.0) -> Hypotheses:
        """Per hypothesis, this one or ``other``'s (of the same K) where ``other`` scores more than ``margin``
        higher."""
        take = other.score > self.score + margin
        return Hypotheses(
            **{
                f.name: np.where(
                    take.reshape((-1,) + (1,) * (getattr(self, f.name).ndim - 1)),
                    getattr(other, f.name),
                    getattr(self, f.name),
                )
                for f in dataclasses.fields(self)
            }
        )


@dataclass(frozen=True)
class Refinement:
    """The refined pose of one image: ``q`` (4,) wxyz, ``t`` (3,) m, ``score`` 0..1, ``converged``, and why not.

    ``hypotheses`` holds every start's result: ``q`` (K, 4), ``t`` (K, 3), ``score``, ``iou``, ``ncc``, ``chamfer``,
    ``inliers``, ``cost`` (K,) (NaN for starts that were skipped or dropped after the first stage, and for all of
    them when the answer came from a fallback); ``best`` is the index of the answer among them, -1 when there is
    none or when it came from a fallback. ``fit`` holds the answer's own ``iou``, ``ncc``, ``chamfer`` and
    ``inliers`` (what its score is made of), ``tried`` the fallbacks that ran (``"flips"``, ``"search"``, in
    order), ``source`` where the answer came from (``"starts"`` or one of them), and ``lighting`` the camera-frame
    :class:`~jaxpose.render.Lighting` fitted to the image at the answer where the refiner estimated the lighting
    (:class:`~jaxpose.refine.config.LightingConfig`; None otherwise), ``response`` the camera's curve the renders
    were read through where the image was not read as drawn (a :class:`~jaxpose.refine.response.Response`,
    :class:`~jaxpose.refine.config.ResponseConfig`; None otherwise)."""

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
    lighting: object = None  # the lighting fitted at the answer, where the refiner estimated it (a Lighting)
    response: object = None  # the camera's response fitted to the image, where it was not the identity

    @classmethod
    def failed(cls, reason: str, k: int = 0) -> Refinement:
        """No answer (NaN pose, score 0, not converged) for ``reason``, from ``k`` starts."""
        nan4, nan3 = np.full(4, np.nan), np.full(3, np.nan)
        return cls(nan4, nan3, 0.0, False, reason, -1, {"q": np.full((k, 4), np.nan), "t": np.full((k, 3), np.nan)})

    @classmethod
    def of(cls, hyps: Hypotheses, starts: int, converged: bool, tried: tuple, source: str) -> Refinement:
        """The answer of ``hyps`` (its best), with every one of the ``starts`` given starts' results."""
        best = hyps.best
        hyp = {name: np.full(starts, np.nan) for name in ("score", "iou", "ncc", "chamfer", "inliers", "cost")}
        hyp["q"], hyp["t"] = np.full((starts, 4), np.nan), np.full((starts, 3), np.nan)
        given = hyps.start >= 0  # the given starts' results (a fallback's, or a start of the refiner's own, are -1)
        for name in hyp:
            hyp[name][hyps.start[given]] = getattr(hyps, name)[given]
        return cls(
            q=hyps.q[best],
            t=hyps.t[best],
            score=float(hyps.score[best]),
            converged=bool(converged),
            reason="" if converged else "the best fit is weak (low score or inlier share) or still moving",
            best=int(hyps.start[best]),
            hypotheses=hyp,
            fit={name: float(getattr(hyps, name)[best]) for name in ("iou", "ncc", "chamfer", "inliers")},
            tried=tuple(tried),
            source=source,
        )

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
