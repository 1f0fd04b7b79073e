"""Wall time to build a dataset at full scale (default clean-3k: 125,000 images) on this machine.

    .venv/bin/python bench/bench_synth.py [--recipe clean-3k] [--scale 1] [--out DIR] [--keep]

Runs `jaxpose synth` in-process from nothing (poses, labels, rendering on one process per core, shards with
checksums) into a temporary folder, and prints the time, the rate and the folder's size. Goal for clean-3k:
under 5 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from jaxpose import datasets
from jaxpose.datasets import store


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="clean-3k")
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--out")
    parser.add_argument("--keep", action="store_true", help="keep the dataset folder")
    args = parser.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="jaxpose-bench-")) / args.recipe
    t0 = time.perf_counter()
    datasets.synthesize(args.recipe, out, scale=args.scale)
    dt = time.perf_counter() - t0
    n = len(store.Dataset(out))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    cores = len(os.sched_getaffinity(0))
    print(f"{args.recipe} at scale {args.scale:g}: {n} images in {dt:.0f} s ({dt / 60:.1f} min, {n / dt:.0f} images/s)")
    print(f"on {cores} cores; {size / 2**30:.2f} GiB in {out}")
    if not args.keep:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
