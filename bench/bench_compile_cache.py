"""``jaxpose refine`` with and without the command's compiled programs kept on disk (``jaxpose.compile_cache``).

    .venv/bin/python bench/bench_compile_cache.py [RUN DATASET] [--limit 30] [--processes 2]

Defaults: ``make demo``'s net8 (``results/small/runs/net8``) on its clean-3k set
(``$JAXPOSE_CACHE/datasets/clean-3k-s0.04-seed0``), ``jaxpose eval --limit``'s fixed random subset of its test split,
top-10 starts, ``--processes`` worker processes. Four runs of the same command, one after another, each into a new
output folder:

1. a warm-up with the cache off (the dataset's trunk features are computed here if they are not cached yet);
2. ``off``: ``JAXPOSE_COMPILE_CACHE=off``, every process compiles its own programs (the command before the cache);
3. ``cold``: the cache on, in an empty folder;
4. ``warm``: the same folder again.

Each run sees ``$JAXPOSE_CACHE``'s datasets, features and sphere points through links in a temporary cache folder,
so its ``xla`` folder starts empty and the user's stays untouched. The records of the four runs, their times
aside, must be the same (checked), and the wall times are printed with the ratio off / warm.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxpose._files import cache_root
from jaxpose.compile_cache import without_jax_cache


def _records(folder: Path) -> list[dict]:
    """The run's records by image, without their times."""
    rows = [json.loads(line) for line in (folder / "records.jsonl").read_text().splitlines()]
    return sorted(({k: v for k, v in r.items() if k != "seconds"} for r in rows), key=lambda r: r["id"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", nargs="?", default="results/small/runs/net8")
    ap.add_argument("dataset", nargs="?", default=str(cache_root() / "datasets" / "clean-3k-s0.04-seed0"))
    ap.add_argument("--limit", type=int, default=30)
    ap.add_argument("--processes", type=int, default=2)
    args = ap.parse_args()
    for path in (args.run, args.dataset):
        if not Path(path).is_dir():
            sys.exit(f"{path}: no such folder (make demo makes the default run and dataset)")
    with tempfile.TemporaryDirectory(prefix="bench-compile-cache-") as tmp:
        tmp = Path(tmp)
        cache = tmp / "cache"
        cache.mkdir()
        for part in ("datasets", "features", "sphere"):
            (cache_root() / part).mkdir(parents=True, exist_ok=True)
            (cache / part).symlink_to(cache_root() / part)
        base = {k: v for k, v in without_jax_cache(os.environ).items() if k != "JAXPOSE_COMPILE_CACHE"}
        base["JAXPOSE_CACHE"] = str(cache)
        seconds, records = {}, {}
        for name, extra in (("warm-up", {"JAXPOSE_COMPILE_CACHE": "off"}), ("off", {"JAXPOSE_COMPILE_CACHE": "off"}),
                            ("cold", {}), ("warm", {})):  # fmt: skip
            out = tmp / name
            cmd = [sys.executable, "-m", "jaxpose.cli", "refine", args.run, args.dataset, "--split", "test"]
            cmd += ["--top-k", "10", "--limit", str(args.limit), "--processes", str(args.processes)]
            cmd += ["--out", str(out)]
            t0 = time.perf_counter()
            subprocess.run(cmd, env={**base, **extra}, check=True, capture_output=True)
            seconds[name] = time.perf_counter() - t0
            records[name] = _records(out)
            print(f"{name:8s} {seconds[name]:6.1f} s", flush=True)
        same = all(records[name] == records["off"] for name in records)
        programs = len(list((cache / "xla").glob("*/*-cache")))
    print(f"records the same in all four runs: {same}; programs kept: {programs}")
    print(f"off / warm: {seconds['off'] / seconds['warm']:.2f}x, off / cold: {seconds['off'] / seconds['cold']:.2f}x")
    if not same:
        sys.exit("the records differ")


if __name__ == "__main__":
    main()
