"""How often does a classifier hand the pose refinement a start inside its basin, and under which view?

    .venv/bin/python experiments/start_coverage.py RUN DATASET [--split all] [--limit 1000] [--out FILE.json]

For a run (for example ``results/paper/runs/net8``) on a dataset's split (a fixed random ``--limit`` of its
images, drawn with seed 0 as ``jaxpose refine --limit`` draws them), it prints the share of images whose
true attitude lies within 20 deg of one of the top-1, top-5 and top-10 attitudes, for each view the classifier
can be shown (``jaxpose refine --view`` offers all but the first):

- ``as-is``: the images as they are;
- ``shift``: each target more than 10 px off centre moved onto the centre by whole pixels (``refine.centred``);
- ``turn``: the same targets seen by the camera turned onto them (``refine.turned_view``, exact for a pinhole);
- ``shift+range`` and ``turn+range``: those views zoomed so that the target looks as large as at the nearest of
  the grid's ranges, its range estimated from its widest extent (``refine.ranging``, the constant measured on
  renders of the model);

each both for the solver's starts (the label attitudes turned onto the target's line of sight, as
``refine.starts_from_labels`` turns them) and for the label attitudes as they are. Then, for the solver's starts
of each view: the top-5 share by true range (a flight-like set's ranges reach beyond the training grid's) and
the distances of the images left without a start. First, the grid's bound: the share of images with any label
attitude (turned) within 20 deg of the truth, the most a classifier on that grid can reach (on the 3000-label
grid, 96.4 % of uniformly random attitudes have one), and how well the range estimate behind ``+range`` reads
the true ranges. Only the classifier runs: no refinement, a few minutes for 1000 images on two cores.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from jaxpose.datasets import store
from jaxpose.learn import metrics
from jaxpose.learn.run import load_run
from jaxpose.pipeline import START_WITHIN_DEG, ClassifierView, range_constant, subset_ids, turned_attitudes
from jaxpose.pose import estimate
from jaxpose.pose.posegrid import PoseGrid
from jaxpose.refine import CENTRE_BEYOND, VIEWS, target_centroid, target_extent

RANGE_BINS = (0.0, 7.0, 8.0, 10.0, 12.0, 13.0, np.inf)
MISS_BINS = (20, 25, 30, 40, 60, 90, 180)


def shares(nearest: np.ndarray, within: float = START_WITHIN_DEG) -> dict:
    """Top-1, top-5 and top-k shares (%) of images whose nearest start (N, k degrees) is within ``within``."""
    return {f"top{n}": float(100 * np.mean(nearest[:, :n].min(axis=1) <= within)) for n in (1, 5, nearest.shape[1])}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="start_coverage", description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("dataset")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=1000, help="a fixed random subset (seed 0) of this many images")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--out", help="write the numbers to this JSON file")
    ap.add_argument("--model", help="the model file the dataset was rendered from (default Tango)")
    args = ap.parse_args(argv)
    ds = store.Dataset(args.dataset)
    run = load_run(args.run, ds)
    ids = subset_ids(ds.split_ids(args.split), args.limit)
    grid = PoseGrid.preset(run.config.level)
    camera = ds.camera()
    images = ds.images(ids)
    centroids = np.stack([target_centroid(im) for im in images])
    q_true = ds.poses["q"][ids]
    ranges = np.linalg.norm(ds.poses["t"][ids], axis=1)
    # the most any classifier on this grid can reach: the truth within the basin of its nearest (turned) label
    q_all = np.asarray(grid.attitudes(), np.float64)
    bound = np.array(
        [
            metrics.rotation_error_deg(q_true[j][None], turned_attitudes(q_all, centroids[j], camera)).min()
            for j in range(len(ids))
        ]
    )
    oracle = float(100 * np.mean(bound <= START_WITHIN_DEG))
    print(
        f"{args.run} on {args.dataset} [{args.split}, {len(ids)} images]: truth within {START_WITHIN_DEG:g} deg; "
        f"the grid's bound (any label attitude, turned): {oracle:.1f} %"
    )
    constant = range_constant(ds, run.config.level, args.model)
    r_est = constant / np.array([target_extent(im) for im in images])
    lo, hi = min(grid.radii), max(grid.radii)
    outside = int(np.sum((r_est < lo) | (r_est > hi)))
    print(
        f"  range estimate (extent constant {constant:.1f} m px, from renders): estimate / truth p10 / p50 / p90 "
        + " / ".join(f"{x:.2f}" for x in np.nanpercentile(r_est / ranges, [10, 50, 90]))
        + f"; {outside} images estimated outside {lo:g}..{hi:g} m (zoomed by the +range views)"
    )
    out = {
        "run": args.run,
        "dataset": args.dataset,
        "split": args.split,
        "images": len(ids),
        "grid_bound": oracle,
        "range_constant": constant,
        "range_estimate_over_truth_p10_p50_p90": np.nanpercentile(r_est / ranges, [10, 50, 90]).tolist(),
        "views": {},
    }
    for name in ("as-is", *VIEWS):
        seen = None if name == "as-is" else ClassifierView(name, camera, CENTRE_BEYOND, constant, grid.radii)
        probs = run.predict(ds, ids=ids, view=seen)[0]
        q_label = np.asarray(estimate.topk_attitudes(probs, grid, args.k)[0], np.float64)
        q_start = np.stack([turned_attitudes(q_label[j], centroids[j], camera) for j in range(len(ids))])
        near_start = metrics.rotation_error_deg(q_true[:, None, :], q_start)
        near_label = metrics.rotation_error_deg(q_true[:, None, :], q_label)
        row = {"starts": shares(near_start), "label_attitudes": shares(near_label)}
        m5 = near_start[:, :5].min(axis=1)
        row["top5_by_range"] = {
            f"{lo:g}-{hi:g} m": [int(s.sum()), float(100 * np.mean(m5[s] <= START_WITHIN_DEG)) if s.any() else None]
            for lo, hi in zip(RANGE_BINS[:-1], RANGE_BINS[1:])
            for s in [(ranges >= lo) & (ranges < hi)]
        }
        row["misses_by_distance"] = dict(
            zip(
                [f"{a}-{b} deg" for a, b in zip(MISS_BINS[:-1], MISS_BINS[1:])],
                np.histogram(m5[m5 > START_WITHIN_DEG], MISS_BINS)[0].tolist(),
            )
        )
        out["views"][name] = row
        st, lab = row["starts"], row["label_attitudes"]
        print(
            f"  {name:11s} starts: "
            + " / ".join(f"{k} {v:.1f} %" for k, v in st.items())
            + "; label attitudes: "
            + " / ".join(f"{k} {v:.1f} %" for k, v in lab.items())
        )
        print(
            "              top-5 by range: "
            + ", ".join(f"{k} {v[1]:.1f} % ({v[0]})" for k, v in row["top5_by_range"].items() if v[1] is not None)
        )
        print(
            "              misses (nearest top-5 start): "
            + ", ".join(f"{k} {v}" for k, v in row["misses_by_distance"].items())
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
