"""How fast does the score under noise fall as a pose turns away from the truth? The calibration of
:attr:`jaxpose.refine.ScoreConfig.appearance_scale`.

    .venv/bin/python experiments/appearance_scale.py \\
        ${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets/gaussian-1-s1-seed0 [--images 30] [--angles 0 1 2 3 5 10]

For ``--images`` test images of a noisy dataset (a fixed random choice, seed 0), the true pose turned by each of
``--angles`` degrees about one random axis per image (not refined) is rendered and looked at as the refiner
looks at its hypotheses, and the share of the energy of render and image it leaves unexplained beyond the noise
(:func:`jaxpose.refine.score.unexplained`) is printed per image, with the median per angle at the end.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jaxpose import compile_cache
from jaxpose.datasets import store
from jaxpose.datasets.origin import dataset_camera, dataset_lighting, dataset_model
from jaxpose.pose import so3
from jaxpose.refine import Refiner, image_edges
from jaxpose.refine.score import unexplained


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path, help="a noisy dataset (gaussian-1, -5 or -10)")
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--angles", type=float, nargs="+", default=[0.0, 1.0, 2.0, 3.0, 5.0, 10.0])
    args = ap.parse_args()
    compile_cache.enable()  # the refiner's programs, kept for the next run (as the jaxpose command does)
    try:
        ds = store.Dataset(args.dataset)
    except store.StoreError as e:
        raise SystemExit(f"appearance_scale: error: {e}") from None
    rng = np.random.default_rng(0)
    test = ds.split_ids("test")
    ids = np.sort(rng.choice(test, min(args.images, len(test)), replace=False))
    angles = np.radians(np.asarray(args.angles))
    print("image | unexplained share at " + " / ".join(f"{a:g}" for a in args.angles) + " deg | noise sigma")
    shares = []
    with Refiner(dataset_model(ds), dataset_camera(ds), lighting=dataset_lighting(ds)) as refiner:
        for i in ids:
            feats = image_edges(ds.images(np.array([i]))[0])
            if feats.sigma <= 0:
                raise SystemExit(f"appearance_scale: error: image {i} of {args.dataset} has no noise")
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            turns = np.asarray(so3.from_rotvec(angles[:, None] * axis), np.float64)
            q = np.asarray(so3.multiply(turns, ds.poses["q"][i][None]), np.float64)
            t = np.repeat(ds.poses["t"][i][None], len(q), axis=0)
            share = unexplained(*refiner.fitter.reads(q, t, feats), feats)
            shares.append(share)
            print(f"{i} | " + " / ".join(f"{u:.4f}" for u in share) + f" | {feats.sigma:.3f}", flush=True)
    median = np.median(np.array(shares), axis=0)
    print("median: " + ", ".join(f"{a:g} deg {u:.4f}" for a, u in zip(args.angles, median, strict=True)))


if __name__ == "__main__":
    main()
