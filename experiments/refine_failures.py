"""Why did the refinement fail where it failed? For the worst images of a refined folder, the objective or the search.

    .venv/bin/python experiments/refine_failures.py results/paper/refine/net8-clean-3k \\
        ${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets/clean-3k-s1-seed0 [--worst 8]

For each of the ``--worst`` images with the largest E_R in the folder's records, it refines once more from the
true pose (one hypothesis, no flip retry, no search) and prints the answer's E_R and score next to the
truth-seeded fit's. A truth-seeded fit that scores above the answer means the objective knew better and the
starts or the fallbacks did not reach it (a search problem); one that scores below it, or drifts away from
the truth, means the objective itself prefers the wrong pose.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from jaxpose.datasets import store
from jaxpose.learn import metrics
from jaxpose.learn.refined import RECORDS, dataset_camera, dataset_lighting, dataset_model
from jaxpose.refine import Refiner, image_edges


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a refined folder (jaxpose eval --refine --out FOLDER)")
    ap.add_argument("dataset", type=Path, help="the dataset it refined")
    ap.add_argument("--worst", type=int, default=8)
    args = ap.parse_args()
    records = [json.loads(line) for line in (args.folder / RECORDS).read_text().splitlines() if line.strip()]
    if not records:
        raise SystemExit(f"{args.folder / RECORDS}: no records")
    ds = store.Dataset(args.dataset)
    ids = np.array([r["id"] for r in records])
    q = np.array([r["q"] for r in records])
    err = metrics.rotation_error_deg(ds.poses["q"][ids], q)
    print("image | E_R answer [deg] | score answer | E_R truth-seeded [deg] | score truth-seeded | range [m]")
    with Refiner(
        dataset_model(ds), dataset_camera(ds), lighting=dataset_lighting(ds), retry_below=None, search_below=None
    ) as refiner:
        for i in np.argsort(-err)[: args.worst]:
            image = ds.images(ids[i : i + 1])[0]
            q_true, t_true = ds.poses["q"][ids[i]], ds.poses["t"][ids[i]]
            out = refiner.refine(image, q_true[None], t_true[None], recentre=False, features=image_edges(image))
            print(
                f"{ids[i]} | {err[i]:.1f} | {records[i]['score']:.3f} | "
                f"{float(metrics.rotation_error_deg(q_true, out.q)):.2f} | {out.score:.3f} | "
                f"{np.linalg.norm(t_true):.1f}"
            )


if __name__ == "__main__":
    main()
