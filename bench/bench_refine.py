"""Pose refinement: seconds per image, and the solver against scipy.optimize.least_squares on the same residuals.

    .venv/bin/python bench/bench_refine.py [--images 20] [--starts 5] [--seed-deg 10]

A fixed set of clean renders of the Tango at 8-12 m (random attitudes, on the boresight: the clean-3k kind),
each with ``--starts`` hypotheses: the truth turned by ``--seed-deg`` degrees about random axes and the range off
by 5 %. Two measurements, in the same run:

1. ``Refiner.refine`` end to end (image edges, renders, depth passes, the solver, the score): seconds per image
   and the errors it reaches.
2. The solver alone, on exactly the problems ``refine`` solves (every stage's edge points and image maps,
   recorded from step 1, each image's look-up table on the device as ``refine`` holds it, converted once per
   image): jaxpose's LM (jit, vmap over the hypotheses) against scipy's least_squares
   (trust-region reflective, Cauchy loss of the same scale, the same analytic Jacobian, a numpy port of the
   same point-to-line residuals with the same look-ups, as many evaluations as jaxpose's iterations),
   hypothesis by hypothesis. The ported residuals are checked against jaxpose's before timing.
Each side is timed as the best of three passes after a warm-up; the ratio is scipy's time over jaxpose's.
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from jaxpose.learn import metrics
from jaxpose.refine import Refiner, passes
from jaxpose.refine.edges import BINS
from jaxpose.refine.solver import solve_many
from jaxpose.render import scene


def np_residuals(xi, R, t, P, n0, w0, origin, table, cam):
    """numpy port of ``jaxpose.refine.solver.residuals`` at pose ``(Exp(xi[:3]) R, t + xi[3:])``: sqrt-weighted
    residuals (M,) and their Jacobian (M, 6)."""
    fx, fy, cx, cy, width, height = cam
    Rx = Rotation.from_rotvec(xi[:3]).as_matrix() @ R
    X = P @ Rx.T + t + xi[3:]
    z = np.maximum(X[:, 2], 1e-6)
    u = np.stack([fx * X[:, 0] / z + cx, fy * X[:, 1] / z + cy], -1)
    ang = np.arctan2(n0[:, 1], n0[:, 0]) % (2 * np.pi)
    b = np.round(ang / (2 * np.pi / BINS)).astype(int) % BINS
    side = int(round((len(table) // BINS) ** 0.5))
    iu = np.clip(np.round(u[:, 0]).astype(int) - origin[1], 0, side - 1)
    iv = np.clip(np.round(u[:, 1]).astype(int) - origin[0], 0, side - 1)
    row = table[(b * side + iv) * side + iu]
    e, m = row[:, :2], row[:, 2:]
    r = np.sum(m * (u - e), -1)
    inside = (u[:, 0] >= 0) & (u[:, 0] <= width - 1) & (u[:, 1] >= 0) & (u[:, 1] <= height - 1)
    w = w0 * inside * np.maximum(np.sum(m * n0, -1), 0.0)
    du = np.zeros((len(P), 2, 3))
    du[:, 0, 0], du[:, 0, 2] = fx / z, -fx * X[:, 0] / z**2
    du[:, 1, 1], du[:, 1, 2] = fy / z, -fy * X[:, 1] / z**2
    rp = X - t - xi[3:]
    skew = np.zeros((len(P), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = rp[:, 2], -rp[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -rp[:, 2], rp[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = rp[:, 1], -rp[:, 0]
    dX = np.concatenate([skew, np.broadcast_to(np.eye(3), skew.shape)], -1)
    J = np.einsum("mi,mij,mjk->mk", m, du, dX)
    sw = np.sqrt(w)
    return sw * r, sw[:, None] * J


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--starts", type=int, default=5)
    ap.add_argument("--seed-deg", type=float, default=10.0)
    args = ap.parse_args()
    n, k = args.images, args.starts
    rng = np.random.default_rng(0)
    refiner = Refiner(scene.tango())
    q = Rotation.random(n, random_state=0).as_quat()[:, [3, 0, 1, 2]]
    t = np.stack([np.zeros(n), np.zeros(n), rng.uniform(8, 12, n)], 1)
    images = refiner.renderer.render(q, t)
    axes = rng.normal(size=(n, k, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    turn = Rotation.from_rotvec(np.radians(args.seed_deg) * axes.reshape(-1, 3))
    q0 = (turn * Rotation.from_quat(np.repeat(q[:, [1, 2, 3, 0]], k, 0))).as_quat()[:, [3, 0, 1, 2]].reshape(n, k, 4)
    t0 = np.repeat(t[:, None], k, 1) * (1 + rng.choice([-0.05, 0.05], size=(n, k, 1)))

    # 1. end to end, recording every solver call's inputs
    calls = []
    real = passes.solve_many

    def recording(R, tt, pts, maps, cam, scale, iterations):
        calls.append((np.asarray(R), np.asarray(tt), tuple(np.asarray(p) for p in pts), maps, cam, scale, iterations))
        return real(R, tt, pts, maps, cam, scale, iterations)

    refiner.refine(images[0], q0[0], t0[0])  # compile
    passes.solve_many = recording
    errors, best = [], np.inf
    for rep in range(3):
        calls.clear()
        start = time.perf_counter()
        outs = [refiner.refine(images[i], q0[i], t0[i]) for i in range(n)]
        best = min(best, (time.perf_counter() - start) / n)
    passes.solve_many = real
    errors = np.array([metrics.rotation_error_deg(q[i], o.q) for i, o in enumerate(outs)])
    rel_t = np.array([np.linalg.norm(o.t - t[i]) / t[i, 2] for i, o in enumerate(outs)])
    print(f"refine, {n} images x {k} starts ({args.seed_deg:g} deg / 5 % seeds), 8-12 m:")
    print(
        f"  {best:.3f} s per image (best of 3); E_R mean {errors.mean():.2f} deg, median {np.median(errors):.2f}, "
        f"{100 * np.mean(errors < 2):.0f} % below 2 deg; relative E_T mean {100 * rel_t.mean():.2f} %"
    )

    # 2. the solver alone: the same problems through jaxpose's LM and through scipy's least_squares
    # jaxpose gets each image's look-up table as refine holds it (on the device, converted once per image); scipy
    # gets the same table as numpy
    device_maps = [maps for _, _, _, maps, _, _, _ in calls]
    problems = [(R, tt, pts, tuple(np.asarray(m) for m in maps), cam, s, it) for R, tt, pts, maps, cam, s, it in calls]
    for R, tt, pts, maps, cam, s, it in problems[:3]:  # the ported residuals are jaxpose's
        from jaxpose.refine.solver import residuals

        r_j, w_j, J_j, _ = residuals(
            jnp.asarray(R[0]),
            jnp.asarray(tt[0]),
            tuple(jnp.asarray(p[0]) for p in pts),
            tuple(jnp.asarray(m) for m in maps),
            cam,
        )
        r_n, J_n = np_residuals(np.zeros(6), R[0], tt[0], pts[0][0], pts[1][0], pts[2][0], maps[0], maps[1], cam)
        sw = np.sqrt(np.asarray(w_j))
        assert np.allclose(sw * np.asarray(r_j), r_n, atol=1e-3) and np.allclose(
            sw[:, None] * np.asarray(J_j), J_n, atol=1e-2
        )

    def run_jax():
        for (R, tt, pts, _, cam, s, it), maps in zip(problems, device_maps, strict=True):
            out = solve_many(
                jnp.asarray(R),
                jnp.asarray(tt),
                tuple(jnp.asarray(p) for p in pts),
                maps,
                cam,
                s,
                it,
            )
            out[0].block_until_ready()

    def run_scipy():
        for R, tt, pts, maps, cam, s, it in problems:
            for h in range(len(R)):
                least_squares(
                    lambda xi: np_residuals(xi, R[h], tt[h], pts[0][h], pts[1][h], pts[2][h], maps[0], maps[1], cam)[0],
                    np.zeros(6),
                    jac=lambda xi: np_residuals(
                        xi, R[h], tt[h], pts[0][h], pts[1][h], pts[2][h], maps[0], maps[1], cam
                    )[1],
                    loss="cauchy",
                    f_scale=s,
                    max_nfev=it,
                    method="trf",
                    x_scale="jac",
                )

    def best_of(fn, reps=3):
        fn()
        times = []
        for _ in range(reps):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    tj, ts = best_of(run_jax), best_of(run_scipy)
    hyps = sum(len(p[0]) for p in problems)
    print(f"solver alone: {len(problems)} solves, {hyps} hypothesis-stages, {n} images:")
    print(f"  jaxpose LM (jit, vmap over hypotheses) {tj / n * 1e3:.1f} ms per image")
    print(f"  scipy.optimize.least_squares (trf, cauchy, analytic jac) {ts / n * 1e3:.1f} ms per image")
    print(f"  ratio scipy / jaxpose: {ts / tj:.1f}x")
    refiner.close()


if __name__ == "__main__":
    main()
