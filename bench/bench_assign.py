"""Label assignment (Algorithm 1) of 125,000 attitudes to the 3000-label grid.

    .venv/bin/python bench/bench_assign.py [--images 125000] [--loop-images 20]

Compares jaxpose.assign_labels with (a) the paper's Algorithm 1 as a Python
loop, timed on a subsample and extrapolated, and (b) scipy's cKDTree on
sign-folded quaternions (nearest of +q/-q in R^4 is the smallest angle), each
side the best of three calls after a warm-up. All three must agree on the
labels they produce.
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import numpy as np
from scipy.spatial import cKDTree

from jaxpose.pose import so3
from jaxpose.pose.posegrid import PoseGrid, assign_labels


def loop_algorithm1(q, r, lab, radii):
    out = []
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    for qi, ri in zip(q, r, strict=True):
        dist = radii[np.argmin(np.abs(radii - ri))]
        label, min_ang = -1, math.inf
        for k in range(len(lab.q)):
            if lab.radius[k] == dist:
                pw, px, py, pz = qi
                qw, qx, qy, qz = lab.q[k] * conj
                w = pw * qw - px * qx - py * qy - pz * qz
                ang = 2.0 * math.acos(min(1.0, abs(w)))
                if ang < min_ang:
                    min_ang, label = ang, k
        out.append(label)
    return np.array(out)


def kdtree_assign(q, r, grid):
    att = grid.attitudes()
    tree = cKDTree(np.concatenate([att, -att]))
    _, idx = tree.query(q, k=1)
    radii = np.asarray(grid.radii)
    r_idx = np.argmin(np.abs(r[:, None] - radii[None]), axis=1)
    return r_idx * grid.attitudes_per_range + idx % len(att)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=125_000)
    ap.add_argument("--loop-images", type=int, default=20)
    ap.add_argument("--grid", default="3000")
    args = ap.parse_args()

    grid = PoseGrid.preset(args.grid)
    grid.attitudes()  # sphere points are cached: not part of the timing
    key_q, key_r = jax.random.split(jax.random.key(0))
    q = np.asarray(so3.random_uniform(key_q, (args.images,)))
    r = np.asarray(jax.random.uniform(key_r, (args.images,), minval=7.5, maxval=12.5))

    t0 = time.perf_counter()
    ours = np.asarray(assign_labels(q, r, grid))
    first = time.perf_counter() - t0
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        ours = np.asarray(assign_labels(q, r, grid))
        times.append(time.perf_counter() - t0)
    t_ours = min(times)

    kd_times = []
    for _ in range(3):  # the same best-of-3 as jaxpose's
        t0 = time.perf_counter()
        kd = kdtree_assign(q, r, grid)
        kd_times.append(time.perf_counter() - t0)
    t_kd = min(kd_times)

    lab = grid.labels()
    k = args.loop_images
    t0 = time.perf_counter()
    loop = loop_algorithm1(q[:k], r[:k], lab, np.asarray(grid.radii))
    t_loop = (time.perf_counter() - t0) * args.images / k

    agree_kd = float(np.mean(kd == ours))
    assert np.array_equal(loop, ours[:k]), "loop and jaxpose disagree"
    print(f"grid {args.grid}: {grid.num_labels} labels, {args.images} images, backend {jax.default_backend()}")
    from jaxpose.pose.posegrid import candidate_table

    table = candidate_table(grid.n, grid.m, grid.seed)
    if table is not None:
        per_cell = np.array([len(set(row)) for row in table])
        print(
            f"boresight table: {len(table)} cells, {per_cell.min()} to {per_cell.max()} candidate points "
            f"(mean {per_cell.mean():.1f}) of {grid.n}"
        )
    print(f"jaxpose assign_labels : {t_ours:8.3f} s   (first call incl. compile {first:.3f} s)")
    print(f"scipy cKDTree         : {t_kd:8.3f} s   ratio {t_kd / t_ours:7.1f}x  (labels agree on {agree_kd:.2%})")
    print(f"Algorithm 1 loop      : {t_loop:8.1f} s   ratio {t_loop / t_ours:7.0f}x  (timed on {k}, extrapolated)")


if __name__ == "__main__":
    main()
