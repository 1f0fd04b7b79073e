"""Wall time and peak memory of sphere_points(n) from nothing (no cache), e.g. the
10242 camera locations of clean-648:

    .venv/bin/python bench/bench_sphere_points.py [--ns 1601 10242]
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import numpy as np

from jaxpose.pose import sphere


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ns", type=int, nargs="+", default=[1601, 10242])
    args = ap.parse_args()
    print(f"backend {jax.default_backend()}")
    for n in args.ns:
        t0 = time.perf_counter()
        pts = sphere.sphere_points(n, cache=False)
        dt = time.perf_counter() - t0
        with jax.enable_x64(True):
            e = float(sphere.thomson_energy(pts))
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        d = np.sqrt(np.maximum(2 - 2 * pts[:2000] @ pts.T, 0))
        d[np.arange(len(d)), np.arange(len(d))] = np.inf  # not its own neighbour
        nn = d.min(1)
        print(
            f"n={n:6d}  {dt:6.1f} s  energy {e:.6f}  nearest-neighbour min/median {nn.min():.4f}/{np.median(nn):.4f}"
            f"  peak RSS so far {peak:.2f} GiB"
        )


if __name__ == "__main__":
    main()
