"""The classifier-free global search: a fallback for an image whose starts all missed the target's attitude.

The truth's nearest grid attitude ranks 30th to 300th by silhouette alone on paper-scale flight-1k's failures:
hence wide local steps about the best silhouettes and a long shortlist rendered in full
(:class:`~jaxpose.refine.config.SearchConfig` has the numbers and the sweep behind them).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxpose.pose import so3
from jaxpose.refine.config import SearchConfig
from jaxpose.refine.hypotheses import Hypotheses
from jaxpose.refine.masks import iou, moments, uint8_level
from jaxpose.refine.passes import Fitter, Observation, staged_pass
from jaxpose.refine.score import distinct
from jaxpose.refine.sensor import foreground_threshold, render_level

__all__ = ["GlobalSearch", "search_table"]


@dataclass(frozen=True)
class GlobalSearch:
    """A search over the lit silhouettes of ``directions x rolls`` attitudes, drawn at a ``shrink``-th of the
    resolution without shadows:

    1. each attitude is put at the range and on the ray that give its lit silhouette the image's area and centroid
       (from :func:`search_table`), drawn, and compared with the image's foreground by the IoU of its lit parts
       (weighting it by the shading's correlation, as the full score does, did worse on paper-scale flight-1k);
    2. for each of ``steps``, the best ``seeds`` distinct attitudes are turned by that angle about the camera's
       three axes, both ways, and compared too;
    3. the best ``shortlist`` distinct attitudes are rendered in full and scored, and the best ``keep`` distinct
       ones by score are refined (:func:`~jaxpose.refine.passes.staged_pass`)."""

    config: SearchConfig = SearchConfig()
    name = "search"
    role = "fallback"

    def wanted(self, hyps: Hypotheses, obs: Observation) -> bool:
        return self.config.below is not None and hyps.top < self.config.below

    def __call__(self, fitter: Fitter, hyps: Hypotheses, obs: Observation) -> Hypotheses:
        cfg, feats, cam = self.config, obs.feats, fitter.camera
        att, area_ref, offset_ref, r_ref = search_table(fitter, cfg)
        k = cfg.shrink
        c_img = np.asarray(feats.centroid, np.float64)
        mask = feats.mask[k // 2 :: k, k // 2 :: k][: cam.height // k, : cam.width // k]
        a_img = max(float(mask.sum()) * k * k, 1.0)
        level = uint8_level(render_level(feats.level, feats.sigma))

        def fit_of(q, rng, aim):  # the IoU of the lit parts (what the image can show) with the image's foreground
            return iou(fitter.renderer.preview(*fitter.aimed(q, rng, aim), shrink=k) > level, mask)

        rng = np.maximum(r_ref * np.sqrt(area_ref / a_img), 1.5 * fitter.reach)
        aim = c_img - offset_ref * (r_ref / rng)[:, None]
        q_all, r_all, aim_all = att, rng, aim
        fit = fit_of(att, rng, aim)
        for step in cfg.steps:
            seeds = distinct(q_all, fit, cfg.seeds, 2.0 * step)
            turns = so3.from_rotvec(jnp.asarray(np.concatenate([np.eye(3), -np.eye(3)]) * np.deg2rad(step)))
            q_new = np.asarray(so3.multiply(turns[None], jnp.asarray(q_all[seeds])[:, None]), np.float64)
            q_new = q_new.reshape(-1, 4)
            r_new, aim_new = np.repeat(r_all[seeds], len(turns)), np.repeat(aim_all[seeds], len(turns), axis=0)
            q_all, r_all = np.concatenate([q_all, q_new]), np.concatenate([r_all, r_new])
            aim_all, fit = np.concatenate([aim_all, aim_new]), np.concatenate([fit, fit_of(q_new, r_new, aim_new)])
        pick = distinct(q_all, fit, cfg.shortlist, 4.0)  # the outline alone ranks poorly: shortlist
        q, t = fitter.aimed(q_all[pick], r_all[pick], aim_all[pick])
        _, _, score = fitter.scored(q, t, feats, np.zeros(len(pick)))
        keep = distinct(q, score, cfg.keep, 10.0)
        return staged_pass(fitter, q[keep], t[keep], obs, start=np.full(len(keep), -1))


def search_table(fitter: Fitter, config: SearchConfig):
    """The search's attitudes (N, 4) and, for each, its lit silhouette's area (px) and centroid offset from the
    principal point (N, 2) px with the model's centre on the boresight at the reference range (m, also returned,
    the model about half the image wide); drawn once per fitter and config at a ``shrink``-th of the resolution."""
    from jaxpose.pose.posegrid import PoseGrid

    tables = fitter.search_tables
    key = (config.directions, config.rolls, config.shrink)
    if key not in tables:
        cam, k = fitter.camera, config.shrink
        att = np.asarray(PoseGrid((1.0,), config.directions, config.rolls).attitudes(), np.float64)
        r_ref = fitter.reach / (0.5 * (cam.width / 2) / cam.fx)  # the model about half the image wide
        centre = np.broadcast_to([cam.cx, cam.cy], (len(att), 2))
        lit = fitter.renderer.preview(*fitter.aimed(att, np.full(len(att), r_ref), centre), shrink=k)
        area, centroid = moments(lit > uint8_level(foreground_threshold(0.0, 1.0)))
        centroid = (centroid + 0.5) * k - 0.5  # block centres in the camera's pixels
        offset = np.where(area[:, None] > 0, centroid - centre, 0.0)
        tables[key] = (att, np.maximum(area, 1.0) * k * k, offset, r_ref)
    return tables[key]
