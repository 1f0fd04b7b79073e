"""The refinement's working parts for one model and camera: :class:`Fitter` renders hypotheses and looks at them as
the image was looked at; :func:`staged_pass` is the staged Levenberg-Marquardt solve of a set of starts, the one
step every strategy (:mod:`~jaxpose.refine.strategies`) is built from.

A pass runs stages of the solver (:mod:`~jaxpose.refine.solver`) at falling Cauchy scales, every hypothesis at
once, with a render of each current estimate between stages: its edges, lifted onto the model with the depth pass,
are what the next stage matches (so only edges that show are matched), and its score guards the pass.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxpose.pose import so3
from jaxpose.pose.camera import Camera
from jaxpose.pose.rotations import matrix_to_quat, quat_to_matrix, rotation_between
from jaxpose.refine.config import RefineConfig
from jaxpose.refine.edges import ImageEdges, look
from jaxpose.refine.hypotheses import Hypotheses
from jaxpose.refine.score import in_view, score
from jaxpose.refine.sensor import read_renders
from jaxpose.refine.solver import solve_many

__all__ = ["Fitter", "Observation", "staged_pass"]


@dataclass(frozen=True, eq=False)
class Observation:
    """One image as the refinement sees it: its edges and foreground (``feats``) and the solver's look-up table of
    them (``lookup``: ``(origin, table)`` as JAX arrays, :meth:`ImageEdges.table`)."""

    feats: ImageEdges
    lookup: tuple

    @classmethod
    def of(cls, feats: ImageEdges, config: RefineConfig) -> Observation:
        origin, table = feats.table(config.edges.windows)
        return cls(feats, (jnp.asarray(origin), jnp.asarray(table)))


class Fitter:
    """What a refinement of one model seen by one camera renders with: the renderer (the images' lighting), the
    model's centre and reach, the config, and the global search's tables once drawn (``search_tables``)."""

    def __init__(self, model, camera: Camera, renderer, config: RefineConfig):
        self.model, self.camera, self.renderer, self.config = model, camera, renderer, config
        self.lighting = None  # one image's lighting (None: the renderer's own)
        self.relighting = None  # or a Relighting: each hypothesis lit as the image is best explained at it
        self.response = None  # or a Response: the camera's curve every render is read through
        lo, hi = np.asarray(model.bounds, np.float64)
        self.centre = (lo + hi) / 2
        self.reach = float(np.linalg.norm(hi - lo) / 2)  # the model's half-diagonal about its centre (m)
        self.search_tables: dict = {}  # the global search's silhouettes, drawn when first needed

    def lit(self, lighting=None, relighting=None) -> Fitter:
        """This fitter rendering under ``lighting`` (a :class:`~jaxpose.render.Lighting`: one image's), or with
        each hypothesis under the lighting fitted to the image at it (``relighting``, a
        :class:`~jaxpose.refine.lighting.Relighting`); neither: the renderer's own. The search's tables are shared."""
        other = copy.copy(self)
        other.lighting, other.relighting = lighting, relighting
        return other

    def sensed(self, response) -> Fitter:
        """This fitter reading every render through a camera's ``response`` (a
        :class:`~jaxpose.refine.response.Response`; None: as drawn)."""
        other = copy.copy(self)
        other.response = response
        return other

    def held(self, q: np.ndarray, t: np.ndarray) -> Fitter:
        """Where each hypothesis is relit: this fitter with the lighting fitted at pose ``q`` (4,), ``t`` (3,) held
        for every render (for finite differences, whose steps must not change the lighting); else this fitter."""
        if self.relighting is None:
            return self
        return self.lit(self.relighting.at(self.renderer, q, t))

    def render(self, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Poses ``q`` (K, 4), ``t`` (K, 3) rendered under this fitter's lighting (K, H, W) uint8."""
        if self.relighting is not None:
            images = self.relighting.render(self.renderer, q, t)
        else:
            images = self.renderer.render(q, t, lighting=self.lighting)
        return images if self.response is None else self.response.apply(images)

    def views(self, q: np.ndarray, t: np.ndarray, like: ImageEdges | None = None, edges: bool = True):
        """Render each pose and find its edges as the image ``like``'s were: the edges (one
        :class:`~jaxpose.refine.edges.Ridges` each), and (foregrounds, smoothed, noise: the squared residual a
        perfect fit leaves against the noisy image). Under the image's noise each render is first read as that
        sensor would on average (:func:`~jaxpose.refine.sensor.read_renders`), smoothed by the image's Gaussian and
        cut at its foreground level; where the image's edges are its foreground's outline, the renders' are theirs.
        Without ``edges`` the edges are left empty (all that a score needs is the rest)."""
        smoothing, level, sigma, wider, outline, gain = (
            (0.7, 0.02, 0.0, None, False, 1.0)
            if like is None
            else (like.smoothing, like.level, like.sigma, like.mask_smoothing, like.outline, like.noise_gain)
        )
        images, noise = self.render(q, t), np.zeros(len(q))
        if sigma > 0:
            images, noise = read_renders(images, sigma, smoothing, gain)
        smooth, masks, found = np.empty(images.shape), np.empty(images.shape, bool), []
        blur = self.config.edges.outline_smoothing
        for i, image in enumerate(images):
            e, masks[i] = look(image, smoothing, level, wider, outline, edges=edges, outline_smoothing=blur)
            smooth[i] = e.smooth
            found.append(e)
        return found, (masks, smooth, noise)

    def edge_points(self, q: np.ndarray, t: np.ndarray, like: ImageEdges | None = None):
        """Render each pose (K, 4), (K, 3) and lift the rendered image's edges onto the model with the depth pass:
        body-frame points (K, M, 3), their gradient directions (K, M, 2), weights (K, M), and the rendered
        (foregrounds, smoothed images, noise) of :meth:`views` (looked at as the image ``like`` was)."""
        k, m = len(q), self.config.max_points
        found, rendered = self.views(q, t, like)
        # each edge pixel's nearest surface within a pixel: an outline's pixel may fall just off its own surface
        depth = self.renderer.depth_at(q, t, [(e.rows, e.cols) for e in found], reach=1)
        R = quat_to_matrix(q)
        P, n0, w0 = np.zeros((k, m, 3)), np.zeros((k, m, 2)), np.zeros((k, m))
        for i, e in enumerate(found):
            z = depth[i]
            ok = np.flatnonzero(np.isfinite(z))
            if len(ok) > m:
                ok = ok[np.linspace(0, len(ok) - 1, m).round().astype(int)]
            X = self.camera.unproject(np.stack([e.u[ok], e.v[ok]], axis=1), z[ok])
            P[i, : len(ok)] = (X - t[i]) @ R[i]  # R^T (X - t), row-wise
            n0[i, : len(ok)] = np.stack([np.cos(e.angle[ok]), np.sin(e.angle[ok])], axis=1)
            w0[i, : len(ok)] = 1.0
        return P, n0, w0, rendered

    def reads(self, q: np.ndarray, t: np.ndarray, feats: ImageEdges) -> tuple[np.ndarray, np.ndarray]:
        """Poses ``q`` (K, 4), ``t`` (K, 3) rendered, read as the noisy sensor of ``feats`` would and smoothed as its
        image was (K, H, W), with the noise a perfect fit would leave (K,): :meth:`views` without foregrounds."""
        from scipy.ndimage import gaussian_filter

        images, noise = read_renders(self.render(q, t), feats.sigma, feats.smoothing, feats.noise_gain)
        return gaussian_filter(images, (0, feats.smoothing, feats.smoothing)), noise

    def scored(self, q: np.ndarray, t: np.ndarray, feats: ImageEdges, chamfer: np.ndarray):
        """(iou, ncc, score) (K,) of poses ``q``, ``t`` against the image of ``feats`` (:func:`score.score`)."""
        _, rendered = self.views(q, t, feats, edges=False)
        return score(rendered, feats, chamfer, self.config.score)

    def aimed(self, q: np.ndarray, rng: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Poses of attitudes ``q`` (K, 4) with the model's centre at range ``rng`` (K,) on the rays through
        pixels ``uv`` (K, 2)."""
        ray = self.camera.ray(uv)
        ray *= (rng / np.linalg.norm(ray, axis=1))[:, None]
        return q, self.centred_at(q, ray)

    def centred_at(self, q: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """The translations (K, 3) that put the model's centre at camera-frame points ``centre`` ((K, 3) or (3,))
        under attitudes ``q`` (K, 4)."""
        return centre - np.einsum("kij,j->ki", quat_to_matrix(q), self.centre)

    def centre_of(self, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Where poses ``q`` (K, 4), ``t`` (K, 3) put the model's centre in the camera frame (K, 3)."""
        return np.einsum("kij,j->ki", quat_to_matrix(q), self.centre) + t

    def recentred(self, qs: np.ndarray, ts: np.ndarray, centroid) -> tuple[np.ndarray, np.ndarray]:
        """Each start turned about the camera centre until its model centre lies on the ray through ``centroid``
        (u, v): the image it predicts shifts across the sensor and stays otherwise the same."""
        centre = self.centre_of(qs, ts)
        ray = self.camera.ray(np.asarray(centroid, np.float64))
        turn = jnp.asarray(rotation_between(centre, np.broadcast_to(ray, centre.shape)))
        qs = np.asarray(so3.multiply(turn, jnp.asarray(qs)), np.float64)
        return qs, np.asarray(so3.rotate(turn, jnp.asarray(ts)), np.float64)

    def blind_start(self, feats: ImageEdges) -> tuple[np.ndarray, np.ndarray]:
        """One start ``q0`` (1, 4), ``t0`` (1, 3) for an image of edges ``feats`` with no classifier: the model
        unturned with its centre on the ray through the target's image centroid, at the range where a sphere of its
        half-diagonal covers the foreground's area (the image centre at 10 half-diagonals when no target is found)."""
        cam = self.camera
        area = float(feats.mask.sum()) if feats.found else 0.0
        if area > 0:
            uv = np.asarray(feats.centroid, np.float64)
            rng = self.reach * np.sqrt(np.pi * cam.fx * cam.fy / area)
        else:
            uv, rng = np.array([cam.cx, cam.cy]), 10.0 * self.reach
        return self.aimed(np.array([[1.0, 0.0, 0.0, 0.0]]), np.array([rng]), uv[None])

    def moved(self, q: np.ndarray, t: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose ``q`` (4,), ``t`` (3,) moved by each row of ``steps`` (K, 6): a turn (rotation vector, rad, camera
        axes) about the model's centre, then a shift of that centre (m, camera axes)."""
        turns = np.asarray(so3.from_rotvec(jnp.asarray(steps[:, :3])), np.float64)
        qs = np.asarray(so3.multiply(jnp.asarray(turns), jnp.asarray(q)[None]), np.float64)
        return qs, self.centred_at(qs, quat_to_matrix(q[None])[0] @ self.centre + t + steps[:, 3:])


def staged_pass(fitter: Fitter, qs: np.ndarray, ts: np.ndarray, obs: Observation, start=None) -> Hypotheses:
    """The staged solve of starts ``qs`` (K, 4), ``ts`` (K, 3) against ``obs`` and the score of what survives:
    after the first stage only the best ``config.keep`` by score go on. ``start`` (K,): which of the refinement's
    given starts each is (default 0..K-1; -1 for a fallback's).

    Guarded by the score: each stage's result is rendered anyway (the next stage lifts its edges from that
    render), so it is scored too, and a hypothesis whose final score falls ``config.switch_margin`` or more below
    its best stage's answers with that stage's pose. On a narrow basin the edge objective can pull a fit off the
    target in a late stage (scores such as 0.89, then 0.00, then 0.71 from one stage to the next)."""
    config, feats = fitter.config, obs.feats
    start = np.arange(len(qs)) if start is None else np.asarray(start, int)
    alive = np.arange(len(qs))  # hypotheses still refined: after the first stage, the best `keep` by score
    q, t, out, kept = np.array(qs, np.float64), np.array(ts, np.float64), None, None
    cam = fitter.camera.intrinsics
    for stage, (scale, iterations) in enumerate(config.stages):
        P, n0, w0, rendered = fitter.edge_points(q[alive], t[alive], feats)
        if out is not None:
            scored = _result(fitter, q[alive], t[alive], out, rendered, feats, start[alive])
            kept = scored if kept is None else kept.better(scored)
            if stage == 1 and len(alive) > config.keep:
                pick = np.sort(np.argsort(-scored.score, kind="stable")[: config.keep])
                alive, P, n0, w0 = alive[pick], P[pick], n0[pick], w0[pick]
                kept = kept.take(pick)
        pts = (jnp.asarray(P), jnp.asarray(n0), jnp.asarray(w0))
        R = jnp.asarray(quat_to_matrix(q[alive]))
        out = solve_many(R, jnp.asarray(t[alive]), pts, obs.lookup, cam, scale, iterations)
        q[alive] = matrix_to_quat(np.asarray(out[0], np.float64))
        t[alive] = np.asarray(out[1], np.float64)
    fine = in_view(q[alive], t[alive])
    # render and compare: the silhouette of each result, found as the image's was, against the image's
    _, rendered = fitter.views(
        np.where(fine[:, None], q[alive], [1.0, 0, 0, 0]),
        np.where(fine[:, None], t[alive], [0, 0, 10.0]),
        feats,
        edges=False,
    )
    final = _result(fitter, q[alive], t[alive], out, rendered, feats, start[alive])
    return final if kept is None else final.better(kept, config.switch_margin)


def _result(fitter: Fitter, q, t, out, rendered, feats: ImageEdges, start) -> Hypotheses:
    """One stage's poses ``q``, ``t`` (K, ...) with the solver's statistics ``out`` and their render's score
    (0 for a pose with NaN or behind the camera)."""
    _, _, cost, inliers, total, chamfer, last = (np.asarray(x, np.float64) for x in out)
    iou, ncc, value = score(rendered, feats, chamfer, fitter.config.score)
    value = np.where(in_view(q, t) & (total > 0), value, 0.0)
    return Hypotheses(q, t, value, iou, ncc, chamfer, inliers, cost, last, start)
