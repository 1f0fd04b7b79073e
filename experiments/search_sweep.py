"""How wide must the global search be? Its settings tried on a refined folder's worst images, the search alone.

    .venv/bin/python experiments/search_sweep.py results/paper/refine/net8-flight-1k \\
        ${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets/flight-1k-s1-seed0 --worst 60 \\
        --variant 24,64,8 --variant 192,192,48

Each ``--variant SEEDS,SHORTLIST,KEEP`` is a :class:`~jaxpose.refine.SearchConfig` with those ``seeds`` (attitudes
turned by each local step), ``shortlist`` (rendered in full and scored) and ``keep`` (refined), the rest its
defaults. For each of the ``--worst`` images with the largest E_R in the folder's records, every variant runs a
:class:`~jaxpose.refine.GlobalSearch` of its config on its own (no classifier start,
no flip retry): one line per image with each variant's E_R and score, then per variant how many ended within
2 deg, their mean E_R and the search's seconds per image.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from refine_failures import worst

from jaxpose import compile_cache
from jaxpose.datasets.origin import dataset_camera, dataset_lighting, dataset_model
from jaxpose.learn import metrics
from jaxpose.refine import GlobalSearch, Observation, Refiner, SearchConfig, image_edges


def _variant(text: str) -> tuple[int, int, int]:
    try:
        seeds, shortlist, keep = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a variant is SEEDS,SHORTLIST,KEEP (three integers), got {text!r}") from None
    if min(seeds, shortlist, keep) < 1:
        raise argparse.ArgumentTypeError(f"a variant's numbers must be >= 1, got {text!r}")
    return seeds, shortlist, keep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a refined folder (jaxpose refine --out FOLDER)")
    ap.add_argument("dataset", type=Path, help="the dataset it refined")
    ap.add_argument("--worst", type=int, default=60)
    ap.add_argument("--variant", type=_variant, action="append", required=True, help="SEEDS,SHORTLIST,KEEP")
    args = ap.parse_args()
    compile_cache.enable()  # the refiner's programs, kept for the next run (as the jaxpose command does)
    ds, ids, err, _ = worst(args.folder, args.dataset, args.worst, prog="search_sweep")
    found = {v: [] for v in args.variant}
    seconds = dict.fromkeys(args.variant, 0.0)
    with Refiner(dataset_model(ds), dataset_camera(ds), lighting=dataset_lighting(ds)) as refiner:
        for image_id, was in zip(ids, err, strict=True):
            image = ds.images(np.array([image_id]))[0]
            obs = Observation.of(image_edges(image), refiner.config)
            line = f"{image_id} (answer {was:.0f} deg):"
            for v in args.variant:
                seeds, shortlist, keep = v
                search = GlobalSearch(SearchConfig(seeds=seeds, shortlist=shortlist, keep=keep))
                start = time.perf_counter()
                out = search(refiner.fitter, None, obs)  # the search alone: it reads no hypotheses before it
                seconds[v] += time.perf_counter() - start
                j = out.best
                e_r = float(metrics.rotation_error_deg(ds.poses["q"][image_id], out.q[j]))
                found[v].append(e_r)
                line += f" {','.join(map(str, v))}: {e_r:.1f} ({out.score[j]:.2f})"
            print(line, flush=True)
    print("seeds,shortlist,keep | within 2 deg | mean E_R [deg] | s per image")
    for v in args.variant:
        e_r = np.array(found[v])
        name, per_image = ",".join(map(str, v)), seconds[v] / len(e_r)
        print(f"{name} | {int((e_r < 2).sum())} of {len(e_r)} | {e_r.mean():.1f} | {per_image:.2f}")


if __name__ == "__main__":
    main()
