"""Classifiers on the domain-shift suite: how often their top-k hands the refinement a start inside its basin.

    .venv/bin/python experiments/shift_classifiers.py --runs RUN[=TRAINING_SET] ... --datasets DIR [DIR ...] \\
        [--split all] [--limit 1000] [--json FILE.json]

For every run (a ``jaxpose train`` folder) and every dataset folder (flight-1k and its shifted recipes,
``jaxpose synth flight-1k-earth`` and the others), on a fixed random ``--limit`` of the split's images (seed 0,
as ``jaxpose refine --limit`` draws them), the images shown to the classifier as they are: the share of images
whose true attitude lies within 20 deg of one of the top-1, top-5 and top-10 starts (the label attitudes turned
onto the line of sight through the target's image centroid, as the refinement starts), and the arg-max label
attitude's mean rotation error. The same numbers as ``experiments/start_coverage.py``'s ``as-is`` row, one
prediction per run and set. Each row also says whether the run's training sets had a randomised appearance or
camera effects (from the training set's manifest, given as ``RUN=TRAINING_SET``), so that a number on a condition
the model saw in training is marked.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from jaxpose.datasets import store
from jaxpose.learn import metrics
from jaxpose.learn.run import load_run
from jaxpose.pipeline import START_WITHIN_DEG, subset_ids, turned_attitudes
from jaxpose.pose import estimate
from jaxpose.pose.posegrid import PoseGrid
from jaxpose.refine import target_centroid


def trained_on(folder: Path | None) -> str:
    """What a run's training set varied (its recipe, appearance and effects, from its manifest)."""
    if folder is None:
        return "?"
    fields = store.Dataset(folder).manifest["params"].get("recipe_fields", {})
    return (
        f"{fields.get('name', folder.name)}, appearance {fields.get('appearance', 'fixed')}, effects "
        f"{fields.get('effects', 'none')}"
    )


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="shift_classifiers", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--runs", nargs="+", required=True, help="RUN or RUN=TRAINING_SET (the folder it was trained on, to say so)"
    )
    ap.add_argument("--datasets", type=Path, nargs="+", required=True)
    ap.add_argument("--split", default="all")
    ap.add_argument("--limit", type=int, default=1000)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = []
    print("| run (trained on) | test set | images | top-1 / top-5 / top-10 starts within 20 deg | arg-max mean E_R |")
    print("|---|---|---|---|---|")
    for spec in args.runs:
        run_dir, _, train_set = spec.partition("=")
        run_dir = Path(run_dir)
        seen = trained_on(Path(train_set) if train_set else None)
        for folder in args.datasets:
            ds = store.Dataset(folder)
            run = load_run(run_dir, ds)
            ids = subset_ids(ds.split_ids(args.split), args.limit)
            grid = PoseGrid.preset(run.config.level)
            camera = ds.camera()
            images = ds.images(ids)
            centroids = np.stack([target_centroid(im) for im in images])
            q_true = ds.poses["q"][ids]
            probs = run.predict(ds, ids=ids)[0]
            q_label = np.asarray(estimate.topk_attitudes(probs, grid, args.k)[0], np.float64)
            q_start = np.stack([turned_attitudes(q_label[j], centroids[j], camera) for j in range(len(ids))])
            near = metrics.rotation_error_deg(q_true[:, None, :], q_start)
            share = {n: float(100 * np.mean(near[:, :n].min(axis=1) <= START_WITHIN_DEG)) for n in (1, 5, args.k)}
            argmax = float(np.mean(metrics.rotation_error_deg(q_true, q_label[:, 0])))
            row = {
                "run": str(run_dir),
                "trained_on": seen,
                "dataset": str(folder),
                "recipe": ds.manifest["params"]["recipe"],
                "split": args.split,
                "images": len(ids),
                "starts_within_20deg": share,
                "argmax_E_R_mean": argmax,
            }
            rows.append(row)
            print(
                f"| {run_dir.name} ({seen}) | {row['recipe']} | {len(ids)} | "
                + " / ".join(f"{v:.1f}" for v in share.values())
                + f" % | {argmax:.2f} deg |",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
