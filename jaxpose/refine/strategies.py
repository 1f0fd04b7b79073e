"""The refinement's pieces after the starts' pass, each ``(fitter, hypotheses, observation) -> hypotheses``.

A piece has a ``name``, a ``role`` and ``wanted(hypotheses, observation)``; :class:`~jaxpose.refine.Refiner` runs
its pieces in order, each one that is wanted:

- ``"fallback"``: another way to the answer, tried when the fit so far is weak. Its hypotheses replace the ones
  before only when they score ``RefineConfig.switch_margin`` higher; its name goes into ``Refinement.tried`` and,
  when it wins, ``Refinement.source``. :class:`FlipRetry` and :class:`~jaxpose.refine.search.GlobalSearch`.
- ``"finish"``: works on the answer; its hypotheses replace the ones before (it keeps them where it does not do
  better). :class:`Repass` and :class:`Polish`.

A new fallback is one class here (or in a module of its own) and one config entry in
:mod:`~jaxpose.refine.config`; ``Refiner.pieces`` says where it runs (``docs/architecture.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxpose.pose import so3
from jaxpose.pose.rotations import cube_rotations, quat_to_matrix
from jaxpose.refine.config import FlipConfig, PolishConfig
from jaxpose.refine.hypotheses import Hypotheses
from jaxpose.refine.passes import Fitter, Observation, staged_pass

__all__ = ["FlipRetry", "Polish", "Repass"]

_CUBE = cube_rotations()


@dataclass(frozen=True)
class FlipRetry:
    """A weak best fit is often the right outline with the wrong face forward, for a box-like target: the best fit
    turned by each of the cube's 23 rotations in the body frame (flips by 90 and 180 degrees about its axes),
    about the model's centre, is refined as well."""

    config: FlipConfig = FlipConfig()
    name = "flips"
    role = "fallback"

    def wanted(self, hyps: Hypotheses, obs: Observation) -> bool:
        return self.config.below is not None and hyps.top < self.config.below

    def __call__(self, fitter: Fitter, hyps: Hypotheses, obs: Observation) -> Hypotheses:
        j = hyps.best
        flips = np.asarray(so3.multiply(jnp.asarray(hyps.q[j])[None], jnp.asarray(_CUBE)), np.float64)
        # the model centre of the best fit; a matrix product, not Fitter.centre_of's einsum, which rounds differently
        # and would move the committed answers' last bits
        centre = quat_to_matrix(hyps.q[j : j + 1])[0] @ fitter.centre + hyps.t[j]
        t_flip = fitter.centred_at(flips, centre)  # the same model centre
        return staged_pass(fitter, flips, t_flip, obs, start=np.full(len(flips), -1))


@dataclass(frozen=True)
class Repass:
    """A fallback's answer started far from where it ended: it is refined once more from there, so that its edges
    are lifted at the right pose from the first stage on; kept if it scores at least as high."""

    name = "repass"
    role = "finish"

    def wanted(self, hyps: Hypotheses, obs: Observation) -> bool:
        return bool(hyps.start[0] < 0)

    def __call__(self, fitter: Fitter, hyps: Hypotheses, obs: Observation) -> Hypotheses:
        j = hyps.best
        again = staged_pass(fitter, hyps.q[j : j + 1], hyps.t[j : j + 1], obs, start=hyps.start[j : j + 1])
        return again if again.score[0] >= hyps.score[j] else hyps


@dataclass(frozen=True)
class Polish:
    """A noisy image's answer aligned to the image's pixels: Levenberg-Marquardt on the residual of the smoothed
    image and the smoothed reading of the render, over 6-DoF increments (a turn about the model's centre and a
    shift of it, camera axes). The edges that steer the solver are what the noise blurs, and a dim target's fit
    drifts along them by several degrees where its pixels still tell.

    This is the one Levenberg-Marquardt loop outside :mod:`~jaxpose.refine.solver`, and it cannot be that one: its
    residual is a render (OpenGL, outside JAX), so its Jacobian is taken by finite differences (one render per
    axis, :class:`~jaxpose.refine.config.PolishConfig`) and each step's cost is a render too. The aligned pose is
    kept only if it scores at least as high; its IoU, NCC and score are taken again, the solver's statistics stay
    the fit's."""

    config: PolishConfig = PolishConfig()
    name = "polish"
    role = "finish"

    def wanted(self, hyps: Hypotheses, obs: Observation) -> bool:
        return obs.feats.sigma > 0

    def __call__(self, fitter: Fitter, hyps: Hypotheses, obs: Observation) -> Hypotheses:
        feats, best = obs.feats, hyps.best
        q, t = hyps.q[best].copy(), hyps.t[best].copy()
        image = feats.smooth.reshape(-1)
        delta = np.array([np.deg2rad(self.config.turn_deg)] * 3 + [self.config.shift * t[2]] * 3)
        scorer, fitter = fitter, fitter.held(q, t)  # one lighting for every finite difference
        smooth, _ = fitter.reads(q[None], t[None], feats)
        r0 = smooth[0].reshape(-1) - image
        cost, damping = float(r0 @ r0), 1e-3
        for _ in range(self.config.iterations):
            shifted, _ = fitter.reads(*fitter.moved(q, t, np.diag(delta)), feats)
            J = (shifted.reshape(6, -1) - (r0 + image)[None]).T  # per unit of each axis' delta (N, 6)
            A, g = J.T @ J, J.T @ r0
            if not np.any(A):
                break
            while damping < 1e6:
                step = -np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), g)
                q1, t1 = (x[0] for x in fitter.moved(q, t, (step * delta)[None]))
                smooth, _ = fitter.reads(q1[None], t1[None], feats)
                r1 = smooth[0].reshape(-1) - image
                if float(r1 @ r1) < cost:
                    q, t, r0, cost, damping = q1, t1, r1, float(r1 @ r1), max(damping / 10.0, 1e-6)
                    break
                damping *= 10.0
            else:
                break
            if np.max(np.abs(step)) < 0.05:  # a twentieth of the finite-difference step: settled
                break
        iou, ncc, score = scorer.scored(q[None], t[None], feats, hyps.chamfer[best : best + 1])
        if not score[0] >= hyps.score[best]:
            return hyps
        return hyps.at(best, q=q, t=t, score=score[0], iou=iou[0], ncc=ncc[0])
