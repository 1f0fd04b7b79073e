"""Time to reach the published Thomson energy: jaxpose against scipy L-BFGS multi-start.

    .venv/bin/python bench/bench_thomson.py [--ns 64 100] [--tol 1e-8]

Both run the same number of random starts: jaxpose side by side (vmap, one
jit), the peer with scipy's L-BFGS-B on the 3n coordinates (points normalised
inside the objective, analytic numpy gradient, ftol 1e-15 so that it does not
stop short of the 1e-8 target), one start after another. The figure of merit
is wall time per start that reaches the published energy (a hit), jaxpose's
cold (including compilation) and warm.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from jaxpose.pose import sphere  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "reference" / "thomson_energies.csv"


def published() -> dict[int, float]:
    rows = csv.DictReader(line for line in REFERENCE.read_text().splitlines() if not line.startswith("#"))
    return {int(r["n"]): float(r["energy"]) for r in rows}


def energy_grad_numpy(flat: np.ndarray, n: int):
    y = flat.reshape(n, 3)
    norm = np.linalg.norm(y, axis=1, keepdims=True)
    x = y / norm
    diff = x[:, None, :] - x[None, :, :]
    d = np.sqrt(np.sum(diff * diff, -1))
    np.fill_diagonal(d, np.inf)
    e = 0.5 * np.sum(1.0 / d)
    gx = -np.sum(diff / d[..., None] ** 3, axis=1)
    gy = (gx - np.sum(gx * x, 1, keepdims=True) * x) / norm  # chain rule through the normalisation
    return e, gy.reshape(-1)


def scipy_starts(n: int, target: float, tol: float, starts: int, seed: int = 0):
    """``starts`` random L-BFGS runs, one after another: (seconds, hits)."""
    rng = np.random.default_rng(seed)
    hits = 0
    t0 = time.perf_counter()
    for _ in range(starts):
        x0 = rng.normal(size=(n, 3))
        res = minimize(
            energy_grad_numpy,
            x0.ravel(),
            args=(n,),
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": 10000, "ftol": 1e-15, "gtol": 1e-10},
        )
        hits += abs(res.fun - target) <= tol * target
    return time.perf_counter() - t0, hits


def jaxpose_starts(n: int, target: float, tol: float, starts: int, seed: int = 0):
    """``starts`` random starts relaxed side by side in one call: (seconds, hits)."""
    t0 = time.perf_counter()
    _, _, states = sphere.solve(n, seed=seed, restarts=starts)
    hits = int(np.sum(np.abs(np.asarray(states.energy) - target) <= tol * target))
    return time.perf_counter() - t0, hits


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", type=int, nargs="+", default=[64, 100])
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--starts", type=int, default=64)
    args = ap.parse_args()
    ref = published()
    print(f"backend {jax.default_backend()}, tolerance {args.tol:g} relative")
    for n in args.ns:
        cold, hits = jaxpose_starts(n, ref[n], args.tol, args.starts)
        warm, _ = jaxpose_starts(n, ref[n], args.tol, args.starts)
        peer, peer_hits = scipy_starts(n, ref[n], args.tol, args.starts)
        per_cold, per_warm = cold / max(hits, 1), warm / max(hits, 1)
        per_peer = peer / max(peer_hits, 1)
        print(
            f"n={n:4d}  {args.starts} starts each  jaxpose {cold:6.2f} s cold / {warm:5.2f} s warm, {hits} hits"
            f"  |  scipy L-BFGS {peer:6.2f} s, {peer_hits} hits"
            f"  |  time per hit: ratio {per_peer / per_cold:5.1f}x cold, {per_peer / per_warm:5.1f}x warm"
        )


if __name__ == "__main__":
    main()
