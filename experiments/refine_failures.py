"""Why did the refinement fail where it failed? For the worst images of a refined folder, the objective or the search.

    .venv/bin/python experiments/refine_failures.py results/paper/refine/net8-clean-3k \\
        ${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets/clean-3k-s1-seed0 [--worst 8]

For each of the ``--worst`` images with the largest E_R in the folder's records, it refines once more from the
true pose and from the true pose turned by ``--seed-deg`` about a random axis (one hypothesis each, no flip
retry, no search), and prints the answer's E_R and score next to those fits'. A truth-seeded fit that scores
above the answer means the score knows better; a turned seed that drifts far from the truth means the
solver's basin there is smaller than the turn, so the starts, flips and search candidates must land closer
than that (a basin problem, not a ranking one).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jaxpose import compile_cache
from jaxpose.datasets import store
from jaxpose.datasets.origin import dataset_camera, dataset_lighting, dataset_model
from jaxpose.learn import metrics
from jaxpose.pipeline import RECORDS, answers, read_records
from jaxpose.pose import so3
from jaxpose.refine import RefineConfig, Refiner, image_edges


def worst(folder: Path, dataset: Path, n: int, prog: str = "refine_failures"):
    """The dataset, the ``n`` image ids of a refined folder with the largest E_R (worst first), their E_R (deg) and
    their records; a folder without records or a path that is not a dataset ends the script with one line."""
    records = list(read_records(folder / RECORDS).values())  # the resume's reader: a torn line is skipped
    if not records:
        raise SystemExit(f"{folder / RECORDS}: no records")
    try:
        ds = store.Dataset(dataset)
    except store.StoreError as e:
        raise SystemExit(f"{prog}: error: {e}") from None
    ids, q, _, found = answers(records)
    # an image without an answer (NaN pose) is the worst, as the refined summary scores it: not dropped by a NaN
    err = np.where(found, metrics.rotation_error_deg(ds.poses["q"][ids], q), 180.0)
    order = np.argsort(-err)[:n]
    return ds, ids[order], err[order], [records[i] for i in order]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a refined folder (jaxpose refine --out FOLDER)")
    ap.add_argument("dataset", type=Path, help="the dataset it refined")
    ap.add_argument("--worst", type=int, default=8)
    ap.add_argument("--seed-deg", type=float, default=3.0, help="the turned seed's angle from the truth")
    args = ap.parse_args()
    compile_cache.enable()  # the refiner's programs, kept for the next run (as the jaxpose command does)
    ds, ids, err, records = worst(args.folder, args.dataset, args.worst)
    print(
        "image | E_R answer [deg] | score answer | from the truth: E_R [deg] / score | "
        f"from {args.seed_deg:g} deg off: E_R [deg] / score | range [m]"
    )
    rng = np.random.default_rng(0)
    plain = RefineConfig().without_fallbacks()
    with Refiner(dataset_model(ds), dataset_camera(ds), lighting=dataset_lighting(ds), config=plain) as refiner:
        for i in range(len(ids)):
            image = ds.images(ids[i : i + 1])[0]
            feats = image_edges(image)
            q_true, t_true = ds.poses["q"][ids[i]], ds.poses["t"][ids[i]]
            axis = rng.normal(size=3)
            turn = so3.from_rotvec(np.radians(args.seed_deg) * axis / np.linalg.norm(axis))
            fits = []
            for q0 in (q_true, np.asarray(so3.multiply(turn, q_true), np.float64)):
                out = refiner.refine(image, q0[None], t_true[None], recentre=False, features=feats)
                fits.append(f"{float(metrics.rotation_error_deg(q_true, out.q)):.2f} / {out.score:.3f}")
            print(
                f"{ids[i]} | {err[i]:.1f} | {records[i]['score']:.3f} | {fits[0]} | {fits[1]} | "
                f"{np.linalg.norm(t_true):.1f}"
            )


if __name__ == "__main__":
    main()
