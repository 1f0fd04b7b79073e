"""Where does a classifier go wrong? Its test errors by range, by distance to a label boundary, by brightness and
by confused label pair.

    .venv/bin/python experiments/classifier_errors.py RUN DATASET [RUN ...] [--split test]

For each run (trained on DATASET's level, for example ``results/paper/runs/net6`` on
``${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets/clean-18-s1-seed0``) it prints, for the split's images:
- accuracy, and the errors at each range, with how many of them took the wrong range;
- the errors by boundary margin: how much nearer the true attitude is to its own label attitude than to the
  next one (deg); an error at a small margin is a boundary case, one at a large margin a confusion;
- the errors by brightness quartile: the mean grey level of the target's pixels (those above 4 of 255);
- the most frequent (true, predicted) label attitude pairs, and the angle between their label attitudes.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from jaxpose.datasets import store
from jaxpose.learn.run import load_run
from jaxpose.pose import so3
from jaxpose.pose.posegrid import PRESETS


def brightness(images: np.ndarray) -> np.ndarray:
    """Mean grey level of each image's target pixels (above 4 of 255; 0 for an image without one)."""
    x = images.astype(np.float32)
    fg = x > 4
    count = fg.sum(axis=(1, 2))
    return np.where(count > 0, (x * fg).sum(axis=(1, 2)) / np.maximum(count, 1), 0.0)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="classifier_errors", description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="run folders, then the dataset (last)")
    ap.add_argument("--split", default="test")
    args = ap.parse_args(argv)
    if len(args.runs) < 2:
        ap.error("give at least one run folder and then the dataset")
    *runs, dataset = args.runs
    try:
        ds = store.Dataset(dataset)
    except store.StoreError as e:
        raise SystemExit(f"classifier_errors: error: {e}") from None
    ids = ds.split_ids(args.split)
    poses = ds.poses[ids]
    light = brightness(ds.images(ids))
    edges = np.quantile(light, [0, 0.25, 0.5, 0.75, 1])
    for path in runs:
        run = load_run(path, ds)
        level = run.config.level
        grid = PRESETS[level]
        lab = grid.labels()
        probs, _, _ = run.predict(ds, args.split)
        y, yhat = poses[f"label_{level}"], probs.argmax(axis=1)
        wrong = y != yhat
        att = grid.attitudes()
        ang = np.degrees(np.asarray(so3.angle_between(poses["q"][:, None, :], att[None])))
        near = np.sort(ang, axis=1)
        margin = near[:, 1] - near[:, 0]
        print(f"{path} on {dataset} [{args.split}, {len(ids)} images, level {level}]")
        print(f"  accuracy {100 * (1 - wrong.mean()):.2f} % ({wrong.sum()} errors)")
        for r in np.unique(poses["range"]):
            m = poses["range"] == r
            ranges = (lab.range_index[y[m]] != lab.range_index[yhat[m]]).sum()
            print(f"  range {r:g} m: {m.sum()} images, {wrong[m].sum()} errors ({ranges} of the wrong range)")
        bands = (0, 2, 5, 10, 20, 45, 180)
        counts = [int((wrong & (margin >= a) & (margin < b)).sum()) for a, b in zip(bands[:-1], bands[1:])]
        shares = [100 * ((margin >= a) & (margin < b)).mean() for a, b in zip(bands[:-1], bands[1:])]
        print(
            "  errors by boundary margin [deg]: "
            + ", ".join(
                f"{a}-{b}: {c} ({s:.1f} % of images)" for a, b, c, s in zip(bands[:-1], bands[1:], counts, shares)
            )
        )
        quart = []
        for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            m = (light >= a) & ((light < b) if k < 3 else (light <= b))
            quart.append(f"{a:.1f}-{b:.1f}: {wrong[m].sum()} of {m.sum()}")
        print("  errors by brightness quartile (mean target grey level): " + ", ".join(quart))
        # a label's attitude on its sphere: label index = range * (n m) + point * m + roll
        per = grid.attitudes_per_range
        pairs = collections.Counter(zip(y[wrong] % per, yhat[wrong] % per))
        top = []
        for (a, b), c in pairs.most_common(5):
            deg = float(np.degrees(so3.angle_between(att[a], att[b])))
            top.append(f"{a} -> {b}: {c} ({deg:.0f} deg apart)")
        print("  most confused label attitudes (true -> predicted): " + "; ".join(top))


if __name__ == "__main__":
    main()
