"""From a few pose hypotheses (a classifier's top-k labels) to one continuous 6-DoF pose, with a confidence.

:class:`Refiner` holds what does not change from image to image (the model, a renderer for depth and silhouettes,
the compiled solver, one :class:`~jaxpose.refine.config.RefineConfig`) and runs, for one image:

1. its edges (:func:`~jaxpose.refine.edges.image_edges`); no target seen -> a flagged, non-converged answer;
2. each start put on the ray through the target's image centroid, keeping its range, and turned by the same small
   rotation (a label's attitude is the one seen on the boresight);
3. the staged pass of those starts (:func:`~jaxpose.refine.passes.staged_pass`): Levenberg-Marquardt at falling
   Cauchy scales, every hypothesis at once, and a render-and-compare score (:mod:`~jaxpose.refine.score`) of each
   result; the best is the answer and its score the confidence;
4. its pieces in order (:mod:`~jaxpose.refine.strategies`): the flip retry and the global search when the best
   score is weak (each kept only if it scores ``switch_margin`` higher), a second pass of a fallback's answer, and
   on a noisy image the polish against the pixels;
5. the convergence test (:class:`~jaxpose.refine.config.ConvergedConfig`).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxpose.pose import so3
from jaxpose.pose.camera import PAPER_CAMERA, Camera
from jaxpose.pose.rotations import quat_to_matrix, rotation_between
from jaxpose.refine.config import RefineConfig
from jaxpose.refine.edges import ImageEdges, image_edges
from jaxpose.refine.hypotheses import Hypotheses, Refinement
from jaxpose.refine.lighting import Relighting
from jaxpose.refine.passes import Fitter, Observation, staged_pass
from jaxpose.refine.score import geometry, in_view
from jaxpose.refine.search import GlobalSearch
from jaxpose.refine.strategies import FlipRetry, Polish, Repass

__all__ = ["Refiner", "intensities", "refine", "starts_from_labels"]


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


def starts_from_labels(q_label, range_label, centroid, camera: Camera = PAPER_CAMERA, centre=(0.0, 0.0, 0.0)):
    """Starting poses from label attitudes ``q_label`` (K, 4) and ranges (K,) for a target whose image centroid
    is ``centroid`` ``(u, v)``: the label's pose (target on the boresight at its range, ``centre`` of the model
    there) is turned about the camera centre onto the centroid's ray. Returns ``q0`` (K, 4), ``t0`` (K, 3)."""
    q_label = np.atleast_2d(np.asarray(q_label, np.float64))
    r = np.broadcast_to(np.asarray(range_label, np.float64), (len(q_label),))
    ray = np.broadcast_to(camera.ray(np.asarray(centroid, np.float64)), (len(q_label), 3))
    turn = jnp.asarray(rotation_between(np.broadcast_to([0.0, 0.0, 1.0], ray.shape), ray))
    t_label = np.stack([np.zeros_like(r), np.zeros_like(r), r], axis=1)
    t_label = t_label - np.einsum("kij,j->ki", quat_to_matrix(q_label), np.asarray(centre, np.float64))
    q0 = np.asarray(so3.multiply(turn, jnp.asarray(q_label)), np.float64)
    t0 = np.asarray(so3.rotate(turn, jnp.asarray(t_label)), np.float64)
    return q0, t0


class Refiner:
    """Refines poses of one model seen by one camera; reuse it across images (it compiles once per shape).

    ``renderer`` is a :class:`~jaxpose.render.Renderer` of the same model and camera (made here when not given,
    with ``lighting``: the images' lighting, 4x MSAA as the datasets are rendered, and closed with the refiner; a
    renderer given stays the caller's to close); ``config`` every setting
    (:class:`~jaxpose.refine.config.RefineConfig`). ``pieces`` are run after the starts' pass, in order
    (:mod:`~jaxpose.refine.strategies`); give your own tuple to add, drop or reorder them."""

    def __init__(
        self,
        model,
        camera: Camera = PAPER_CAMERA,
        *,
        lighting=None,
        renderer=None,
        config: RefineConfig | None = None,
        pieces: tuple | None = None,
    ):
        config = RefineConfig() if config is None else config
        if not isinstance(config, RefineConfig):
            raise ValueError(f"config must be a RefineConfig, got {config!r}")
        self._owns_renderer = renderer is None  # a renderer given is the caller's to close
        self._plain = None  # this refiner without its fallbacks, for cleared images (made when first needed)
        if renderer is None:
            from jaxpose.render import Lighting, Renderer

            renderer = Renderer(model, camera, lighting=Lighting() if lighting is None else lighting, samples=4)
        if renderer.camera != camera:
            raise ValueError(f"the renderer's camera {renderer.camera} is not the refiner's {camera}")
        self.model, self.camera, self.renderer, self.config = model, camera, renderer, config
        self.fitter = Fitter(model, camera, renderer, config)
        if pieces is None:
            pieces = (FlipRetry(config.flips), GlobalSearch(config.search), Repass(), Polish(config.polish))
        for piece in pieces:
            if getattr(piece, "role", None) not in ("fallback", "finish") or not callable(piece):
                raise ValueError(f"a piece needs a role ('fallback' or 'finish'), wanted() and a call, got {piece!r}")
        self.pieces = tuple(pieces)

    @property
    def centre(self) -> np.ndarray:
        """The model's bounding-box centre (3,) m, in its body frame: what the starts put on the line of sight."""
        return self.fitter.centre

    def with_config(self, config: RefineConfig, pieces: tuple | None = None) -> Refiner:
        """A refiner of the same model, camera and renderer under another ``config`` (and ``pieces``): closing it
        leaves the shared renderer open; closing this one closes it."""
        return Refiner(self.model, self.camera, renderer=self.renderer, config=config, pieces=pieces)

    def close(self) -> None:
        """Close the renderer, if this refiner made it."""
        if self._owns_renderer:
            self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def edge_points(self, q: np.ndarray, t: np.ndarray, like: ImageEdges | None = None):
        """:meth:`Fitter.edge_points <jaxpose.refine.passes.Fitter.edge_points>` of this refiner."""
        return self.fitter.edge_points(q, t, like)

    def refine(
        self, image, q0, t0, *, recentre: bool = True, features: ImageEdges | None = None, sun=None
    ) -> Refinement:
        """Refine ``K`` starts ``q0`` (K, 4) wxyz, ``t0`` (K, 3) m against one grayscale ``image`` (H, W).

        With ``recentre`` each start is first moved onto the target's image centroid (keeping its range).
        ``features``: the image's :func:`~jaxpose.refine.edges.image_edges` when already found. ``sun``: the
        direction toward the sun in the camera frame (3,), when it is known (a chaser knows its own attitude):
        each hypothesis' lighting is then fitted with the sun within ``config.lighting.tolerance_deg`` of it, as
        with ``config.lighting.estimate`` (:class:`~jaxpose.refine.config.LightingConfig`) but for the direction."""
        cam = self.camera
        img = intensities(image)
        if img.shape != (cam.height, cam.width):
            raise ValueError(f"image must be ({cam.height}, {cam.width}) for this camera, got shape {img.shape}")
        q0, t0 = _starts(q0, "q0", 4), _starts(t0, "t0", 3)
        if len(q0) != len(t0):
            raise ValueError(f"q0 and t0 must hold the same number of hypotheses, got {len(q0)} and {len(t0)}")
        if len(q0) == 0:
            raise ValueError("refine needs at least one hypothesis (q0 (K, 4), t0 (K, 3) with K >= 1), got none")
        reaches = self.config.max_range_reaches
        with np.errstate(over="ignore", invalid="ignore"):
            norm = np.linalg.norm(q0, axis=1)
            far = np.linalg.norm(t0, axis=1) > reaches * self.fitter.reach
        ok = in_view(q0, t0) & (norm > 1e-9) & (norm < 1e9) & ~far
        if not ok.any():
            return Refinement.failed(
                "no usable hypothesis: every start has NaN, a zero or absurd quaternion, or the target behind the "
                f"camera or more than {reaches:g} model half-diagonals away",
                len(q0),
            )
        if sun is not None:
            sun = np.asarray(sun, np.float64)
            if sun.shape != (3,) or not np.all(np.isfinite(sun)) or not np.linalg.norm(sun) > 0:
                raise ValueError(f"sun must be a finite non-zero camera-frame direction (3,), got {sun!r}")
        feats = image_edges(img, config=self.config.edges) if features is None else features
        qs, ts = q0[ok] / np.linalg.norm(q0[ok], axis=1, keepdims=True), t0[ok]
        index = np.flatnonzero(ok)
        cuts = self._cleared(img, qs, ts, feats)
        if not cuts:
            return self._solve(img, feats, qs, ts, index, len(q0), recentre, sun)
        # a sky that is not black: the target cut out of it near the starts, each way; the best answer wins (a
        # converged one first)
        solver = self if self.config.background.fallbacks else self._without_fallbacks()
        outs = [solver._solve(image, f, qs, ts, index, len(q0), recentre, sun) for image, f in cuts]
        best = max(outs, key=lambda o: (o.converged, o.score))
        apart, rule = _apart(best, outs), self.config.background
        if best.converged and rule.converged_score is not None and best.score < rule.converged_score:
            best = _unconverged(
                best,
                f"the sky behind the target is not black, and the fit to the target cut out of it scores "
                f"{best.score:.2f}, under {rule.converged_score:g}",
            )
        elif best.converged and apart > rule.agree_deg:
            # each cut is self-consistent: a piece of cloud taken for the target can be fitted well. Answers that
            # disagree say the cut, not the fit, is in doubt
            best = _unconverged(
                best,
                f"the sky behind the target is not black, and the target cut out of it two ways gives answers "
                f"{apart:.0f} deg apart",
            )
        return best

    def _without_fallbacks(self) -> Refiner:
        """This refiner without its fallback pieces (the flip retry, the global search), made once."""
        if self._plain is None:
            pieces = tuple(p for p in self.pieces if p.role != "fallback")
            self._plain = Refiner(self.model, self.camera, renderer=self.renderer, config=self.config, pieces=pieces)
            self._plain.fitter = self.fitter
        return self._plain

    def _solve(self, img, feats: ImageEdges, qs, ts, index, starts: int, recentre: bool, sun) -> Refinement:
        """:meth:`refine` of usable starts ``qs``, ``ts`` (the given starts ``index`` of ``starts``) against an image
        and its edges ``feats``."""
        if not feats.found:
            return Refinement.failed("no target found in the image (no foreground or too few edges)", starts)
        if recentre:
            qs, ts = self.fitter.recentred(qs, ts, feats.centroid)
        obs = Observation.of(feats, self.config)
        rule = self.config.lighting
        if not rule.estimate and sun is None:
            return self._read(qs, ts, index, obs, starts)
        # the refiner's own lighting first: an image it explains (the starts' pass scoring `trust` or more, and a
        # converged answer after the pieces) needs no lighting of its own
        own = None
        if sun is None:
            hyps = staged_pass(self.fitter, qs, ts, obs, start=index)
            own = Refinement.of(hyps, starts, _converged(self.config, hyps), (), "starts")
            if hyps.top >= rule.trust:
                out = self._refined(self.fitter, qs, ts, index, obs, starts, first=hyps)
                if out.converged and out.score >= rule.trust:
                    return out
        pixels = img / 255.0 if img.dtype == np.uint8 else img
        fitter = self.fitter.lit(relighting=Relighting(pixels, feats.mask, rule, sun))
        if own is not None and np.all(np.isfinite(own.q)):  # its answer is one more start
            qs, ts, index = np.vstack([qs, own.q]), np.vstack([ts, own.t]), np.append(index, -1)
        out = self._refined(fitter, qs, ts, index, obs, starts)
        if own is None or out.converged or not np.all(np.isfinite(own.q)):
            return out
        return own if _geometry(own) > _geometry(out) else out

    def _read(self, qs, ts, index, obs: Observation, starts: int) -> Refinement:
        """:meth:`_refined` with the renderer's own lighting, and the camera's response fitted
        (:class:`~jaxpose.refine.config.ResponseConfig`): at the starts' best fit, and where it is not the identity
        the image is refined again from the same starts and that fit, every render read through it. Elsewhere the
        starts' pass is reused, and the answers are those without the fit."""
        if not self.config.response.estimate:
            return self._refined(self.fitter, qs, ts, index, obs, starts)
        hyps = staged_pass(self.fitter, qs, ts, obs, start=index)
        response = self._response(hyps, obs.feats)
        if response is None:
            return self._refined(self.fitter, qs, ts, index, obs, starts, first=hyps)
        best = hyps.best
        qs, ts, index = np.vstack([qs, hyps.q[best]]), np.vstack([ts, hyps.t[best]]), np.append(index, -1)
        out = self._refined(self.fitter.sensed(response), qs, ts, index, obs, starts)
        if not np.all(np.isfinite(out.q)):
            return dataclasses.replace(out, response=response)
        # once more, the response fitted at that answer: a fixed point of pose and curve is what counts as converged
        # (a curve fitted at a wrong pose makes that pose look right)
        rule = self.config.response
        hyps = staged_pass(self.fitter.sensed(response), out.q[None], out.t[None], obs, start=np.array([-1]))
        again = self._response(hyps, obs.feats) or response
        more = self._refined(
            self.fitter.sensed(again), np.vstack([qs, out.q]), np.vstack([ts, out.t]), np.append(index, -1), obs, starts
        )
        final = dataclasses.replace(more if np.all(np.isfinite(more.q)) else out, response=again)
        apart = _apart(final, [out])
        if final.converged and apart > rule.agree_deg:
            final = _unconverged(
                final,
                f"the camera's response was fitted: the answers under the curve fitted at the starts and at the "
                f"answer lie {apart:.0f} deg apart",
            )
        return final

    def _response(self, hyps: Hypotheses, feats: ImageEdges):
        """The camera's response fitted at ``hyps``' best fit, or None where it is the identity, explains little
        (:class:`~jaxpose.refine.config.ResponseConfig`) or the fit does not cover the target, under a noise heavier
        than a camera's (``max_sigma``), and on a noise-free image: a camera's image has noise, and the score of a
        noise-free one (its shading's normalised correlation) does not see an exposure, where a noisy image's
        compares the intensities themselves (on one of the renderer's own 40 flight-like images a curve fitted at a
        good fit moved the answer)."""
        from scipy.ndimage import gaussian_filter

        from jaxpose.refine.response import fit_response
        from jaxpose.refine.sensor import observed

        rule, best = self.config.response, hyps.best
        if not 0 < feats.sigma <= rule.max_sigma or not (
            np.all(np.isfinite(hyps.q[best])) and hyps.iou[best] >= rule.iou
        ):
            return None
        render = self.fitter.render(hyps.q[best : best + 1], hyps.t[best : best + 1])[0] / 255.0
        black = float(observed(np.array(0.0), feats.sigma))
        response, left = fit_response(feats.smooth, gaussian_filter(render, feats.smoothing), black, rule)
        if left > rule.explains or response.near_identity(rule.tolerance):
            return None
        return response

    def _cleared(self, img: np.ndarray, qs: np.ndarray, ts: np.ndarray, feats: ImageEdges) -> list:
        """Where the image's sky is not black (:mod:`~jaxpose.refine.background`): for each of
        ``config.background.methods``, the image with its target cut out over black space and that image's edges;
        none where it needs no clearing (on black space nothing is rendered: a start's reach on the sensor, a disk
        about its projected centre, says where its target can be)."""
        from jaxpose.refine.background import cleared

        rule = self.config.background
        if rule.mode == "never" or (rule.mode == "auto" and not self._stray(feats.mask, qs, ts)):
            return []
        silhouettes = np.isfinite(self.renderer.depth(qs, ts))
        if not silhouettes.any():
            return []
        renders = self.renderer.render(qs, ts) if "cut" in rule.methods else None
        out, always = [], dataclasses.replace(rule, mode="always")
        for method in rule.methods:
            cut = cleared(img, silhouettes, feats.mask, feats.level, feats.sigma, always, renders, method=method)
            image = np.rint(cut.image * 255).astype(np.uint8) if img.dtype == np.uint8 else cut.image
            out.append((image, image_edges(image, config=self.config.edges)))
        return out

    def _stray(self, mask: np.ndarray, qs: np.ndarray, ts: np.ndarray) -> bool:
        """Whether more than ``config.background.stray`` of the image's foreground ``mask`` lies beyond every start's
        disk (the model's half-diagonal projected about its centre, grown by the background's reach and margin: on
        black space a start 10 deg and 5 % off holds the whole foreground) and at least ``edge_pixels`` of that on the
        frame's edge. A cheap test, no render."""
        rule, cam = self.config.background, self.camera
        centre = self.fitter.centre_of(qs, ts)
        front = centre[:, 2] > self.fitter.reach
        if not mask.any() or not front.any():
            return False
        centre = centre[front]
        uv = np.stack([cam.fx * centre[:, 0] / centre[:, 2] + cam.cx, cam.fy * centre[:, 1] / centre[:, 2] + cam.cy], 1)
        radius = max(cam.fx, cam.fy) * self.fitter.reach / centre[:, 2]
        grow = (1.0 + rule.reach) * radius + rule.margin
        vv, uu = np.nonzero(mask)
        d2 = (uu[:, None] - uv[None, :, 0]) ** 2 + (vv[:, None] - uv[None, :, 1]) ** 2
        beyond = np.all(d2 > grow[None] ** 2, axis=1)
        # ... and runs off the frame: a target far from every start (a wrong range, an off-centre target) is no
        # bright sky, the Earth's disk always crosses the frame's edge
        edge = (vv == 0) | (uu == 0) | (vv == cam.height - 1) | (uu == cam.width - 1)
        return bool(beyond.sum() > rule.stray * len(vv) and np.sum(beyond & edge) >= rule.edge_pixels)

    def _refined(
        self, fitter: Fitter, qs, ts, index, obs: Observation, starts: int, first: Hypotheses | None = None
    ) -> Refinement:
        """The refinement of starts ``qs``, ``ts`` (the given starts ``index``; -1: one of the refiner's own)
        with ``fitter``: the starts' pass (``first`` when already run), the pieces, the convergence test; where
        each hypothesis is relit, the answer's lighting and the test for a rival that explains the image as
        well."""
        hyps = staged_pass(fitter, qs, ts, obs, start=index) if first is None else first
        seen = [hyps]
        hyps, tried, source = self.run(hyps, obs, fitter, seen=seen)
        out = Refinement.of(hyps, starts, _converged(self.config, hyps), tried, source)
        if fitter.relighting is None or not np.all(np.isfinite(out.q)):
            return out
        out = dataclasses.replace(out, lighting=fitter.relighting.at(self.renderer, out.q, out.t))
        rival = _rival(self.config, hyps, seen)
        if out.converged and rival is not None:
            out = _unconverged(
                out,
                f"ambiguous: an attitude {rival:.0f} deg away explains the image as well under a lighting of its "
                "own (tell the refiner the sun, or the lighting)",
            )
        return out

    def run(
        self, hyps: Hypotheses, obs: Observation, fitter: Fitter | None = None, seen: list | None = None
    ) -> tuple[Hypotheses, list[str], str]:
        """The pieces after the starts' pass, with ``fitter`` (this refiner's by default): the final hypotheses,
        the fallbacks that ran and the answer's source (``"starts"`` or the fallback whose hypotheses won). Each
        piece's hypotheses are appended to ``seen`` when given, kept or not."""
        fitter = self.fitter if fitter is None else fitter
        tried, source = [], "starts"
        for piece in self.pieces:
            if not piece.wanted(hyps, obs):
                continue
            more = piece(fitter, hyps, obs)
            if seen is not None:
                seen.append(more)
            if piece.role == "finish":
                hyps = more
                continue
            tried.append(piece.name)
            if more.top > hyps.top + self.config.switch_margin and self._holds(fitter, hyps, more):
                hyps, source = more, piece.name
        return hyps, tried, source

    def _holds(self, fitter: Fitter, hyps: Hypotheses, more: Hypotheses) -> bool:
        """Whether a fallback's ``more`` may replace ``hyps``: always, unless each hypothesis is relit as the image
        is best explained at it; then only if its geometry is ``config.lighting.geometry_margin`` higher (a
        hypothesis that fits the geometry better is never replaced by one that only matches the shading)."""
        if fitter.relighting is None:
            return True
        margin = self.config.lighting.geometry_margin
        return bool(more.geometry[more.best] >= hyps.geometry[hyps.best] + margin)

    def blind_start(self, feats: ImageEdges) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`Fitter.blind_start <jaxpose.refine.passes.Fitter.blind_start>`: one start with no classifier."""
        return self.fitter.blind_start(feats)

    def refine_many(self, images, q0, t0, *, recentre: bool = True, progress: bool = False) -> list[Refinement]:
        """:meth:`refine` of each image ``(N, H, W)`` with its own starts ``q0`` (N, K, 4), ``t0`` (N, K, 3), with a
        progress bar; one bad image gives its flagged result, the others go on. For a whole dataset split, with
        worker processes and resumable records, see :func:`jaxpose.pipeline.refine_split`."""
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


def _rival(config: RefineConfig, hyps: Hypotheses, seen: list) -> float | None:
    """The angle (deg) to the nearest hypothesis among ``seen`` that scores within
    ``config.lighting.rival_margin`` of the answer's and lies more than ``config.lighting.rival_deg`` from it
    (None when there is none)."""
    rule, best = config.lighting, hyps.best
    q, top = hyps.q[best], hyps.score[best]
    angles = []
    for h in seen:
        close = np.flatnonzero(h.score >= top - rule.rival_margin)
        if len(close):
            dots = np.clip(np.abs(h.q[close] @ q) / np.linalg.norm(h.q[close], axis=1), 0.0, 1.0)
            angles.extend(np.degrees(2 * np.arccos(dots)))
    far = [a for a in angles if a > rule.rival_deg]
    return min(far) if far else None


def _unconverged(out: Refinement, reason: str) -> Refinement:
    """``out`` not converged, for ``reason``."""
    return dataclasses.replace(out, converged=False, reason=reason)


def _apart(best: Refinement, outs: list) -> float:
    """The largest angle (deg) between ``best``'s attitude and the others' answers in ``outs`` (180 for one
    without an answer; 0 for ``best`` alone)."""
    angles = [0.0]
    for o in outs:
        if o is best:
            continue
        if not (np.all(np.isfinite(o.q)) and np.all(np.isfinite(best.q))):
            angles.append(180.0)
            continue
        dot = abs(float(np.dot(o.q, best.q))) / (np.linalg.norm(o.q) * np.linalg.norm(best.q))
        angles.append(float(np.degrees(2 * np.arccos(min(1.0, dot)))))
    return max(angles)


def _geometry(out: Refinement) -> float:
    """The answer's :func:`~jaxpose.refine.score.geometry` (0 for one without a fit)."""
    return float(geometry(out.fit.get("iou", 0.0), out.fit.get("chamfer", 1.0)))


def _converged(config: RefineConfig, hyps: Hypotheses) -> bool:
    rule, best = config.converged, hyps.best
    return bool(hyps.score[best] >= rule.score and hyps.inliers[best] >= rule.inliers and hyps.last[best] <= rule.step)


def refine(image, model, camera: Camera = PAPER_CAMERA, q0=None, t0=None, *, config=None, **kwargs) -> Refinement:
    """One-shot :meth:`Refiner.refine` (builds and closes a :class:`Refiner`; keep one for many images).

    Without starts (``q0`` and ``t0`` None) it starts from the model unturned, centred on the target's image
    centroid at the range that gives it the image's foreground area; that weak start sends it on to the flip
    retry and the classifier-free global search."""
    with Refiner(model, camera, config=config) as r:
        if q0 is None and t0 is None:
            kwargs.setdefault("features", image_edges(intensities(image), config=r.config.edges))
            q0, t0 = r.blind_start(kwargs["features"])
        elif q0 is None or t0 is None:
            raise ValueError("give both q0 and t0, or neither (then the refiner starts blind)")
        return r.refine(image, q0, t0, **kwargs)
