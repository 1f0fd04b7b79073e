"""What does an off-centre target cost the classifier? Its starts on a flight set's images against the same poses
rendered with the camera turned onto the target.

    .venv/bin/python experiments/centring_gap.py RUN DATASET [--split all] [--limit 1000] [--view shift]

For a run and a fixed random ``--limit`` of a dataset's images (seed 0, as ``jaxpose refine --limit``
draws them) it prints the share of images whose true attitude lies within 20 deg of one of the top-5 starts:

- on the images as the refinement shows them to the classifier (``--view``, the default ``shift``; the starts
  are the label attitudes turned onto the target's line of sight, as ``experiments/start_coverage.py`` has them);
- on renders of the same poses by a camera turned onto the body origin (the least turn taking the origin's
  ray onto the boresight, the range kept: ``centred_poses``), where the label attitudes are the starts.

Both by how far the body origin's image lay from the image centre, and how far the target's foreground
centroid lies from the origin's image. A pinhole camera turned about its centre sees the same rays, so the two
differ only by where the target lies in the frame and how it was moved there. On 2026-12-20 this showed that
a classifier trained on boresight-centred renders (``net8-15000-factored``) reaches 100 % on the centred renders
of flight-1k and 95.3 % on the shifted images: the few pixels between a target's centroid and the centre
cost it, which the ``efficientnet-centred`` trunk removes (docs/classifier.md, "Flight-like training images and a
centred view"). The renders use the dataset's model (the Tango, or ``--model``: refused unless its digest is the
manifest's), lighting and MSAA.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial.transform import Rotation

from jaxpose.datasets import store
from jaxpose.datasets.origin import dataset_lighting, dataset_model
from jaxpose.learn import metrics
from jaxpose.learn.run import in_batches, load_run
from jaxpose.pipeline import START_WITHIN_DEG, ClassifierView, range_constant, subset_ids, turned_attitudes
from jaxpose.pose import estimate
from jaxpose.pose.posegrid import PoseGrid
from jaxpose.refine import CENTRE_BEYOND, VIEWS, target_centroid

OFFSET_BINS = (0.0, 10.0, 20.0, 30.0, np.inf)


def centred_poses(q: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4) wxyz, (N, 3) of the targets ``q``, ``t`` seen by the camera turned (about its centre) onto
    each target's body origin: the least rotation taking the origin's direction onto the boresight, applied to
    the attitude and the translation, so the origin lies at (0, 0, range)."""
    from jaxpose.pose.rotations import rotation_between  # the least turn the refiner's starts use too

    t = np.asarray(t, np.float64)
    turn = Rotation.from_quat(rotation_between(t, np.broadcast_to([0.0, 0.0, 1.0], t.shape))[:, [1, 2, 3, 0]])
    r = turn * Rotation.from_quat(np.asarray(q, np.float64)[:, [1, 2, 3, 0]])
    q2 = r.as_quat()[:, [3, 0, 1, 2]]
    q2 *= np.where(q2[:, :1] < 0, -1.0, 1.0)
    return q2, turn.apply(t)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="centring_gap", description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("dataset")
    ap.add_argument("--split", default="all")
    ap.add_argument("--limit", type=int, default=1000, help="a fixed random subset (seed 0) of this many images")
    ap.add_argument("--view", default="shift", choices=VIEWS)
    ap.add_argument("--model", help="the model file the dataset was rendered from (default Tango)")
    args = ap.parse_args(argv)
    from jaxpose.render import Renderer

    ds = store.Dataset(args.dataset)
    run = load_run(args.run, ds)
    if run.trunk is None:
        raise SystemExit(f"{args.run}: an end-to-end run; this script reads frozen-trunk runs")
    grid = PoseGrid.preset(run.config.level)
    camera = ds.camera()
    ids = subset_ids(ds.split_ids(args.split), args.limit)
    q, t = ds.poses["q"][ids], ds.poses["t"][ids]
    centroids = np.stack([target_centroid(im) for im in ds.images(ids)])

    def hits(probs, q_true, cents=None):
        q_label = np.asarray(estimate.topk_attitudes(probs, grid, 5)[0], np.float64)
        if cents is not None:
            q_label = np.stack([turned_attitudes(q_label[j], cents[j], camera) for j in range(len(q_label))])
        return metrics.rotation_error_deg(q_true[:, None, :], q_label).min(axis=1) <= START_WITHIN_DEG

    constant = range_constant(ds, run.config.level, args.model) if "+range" in args.view else None
    view = ClassifierView(args.view, ds.camera(), CENTRE_BEYOND, constant, grid.radii)
    probs = run.predict(ds, ids=ids, view=view)[0]
    shown = hits(probs, q, centroids)
    q2, t2 = centred_poses(q, t)
    model = dataset_model(ds, args.model)  # refused unless it is the model the set was rendered from
    samples = ds.manifest["params"]["msaa_samples"]
    with Renderer(model, camera, lighting=dataset_lighting(ds), samples=samples) as r:
        images = r.render(q2, t2)
    feats = in_batches(lambda x: (run.trunk.apply(x),), images, 16, 1)[0]
    turned = hits(in_batches(lambda x: (run.probs(x),), feats, 64, 1)[0], q2)
    u0, v0 = camera.cx + camera.fx * t[:, 0] / t[:, 2], camera.cy + camera.fy * t[:, 1] / t[:, 2]  # origin's image
    origin_off = np.hypot(u0 - camera.cx, v0 - camera.cy)
    centroid_off = np.hypot(centroids[:, 0] - u0, centroids[:, 1] - v0)
    out = {
        "run": args.run,
        "dataset": args.dataset,
        "images": len(ids),
        "view": args.view,
        "top5_view": float(100 * shown.mean()),
        "top5_turned_renders": float(100 * turned.mean()),
        "missed_in_view_only": int(np.sum(~shown & turned)),
        "missed_in_renders_only": int(np.sum(shown & ~turned)),
        "by_origin_offset_px": {},
        "centroid_to_origin_px_p50_p90_max": np.nanpercentile(centroid_off, [50, 90, 100]).tolist(),
    }
    print(
        f"{args.run} on {args.dataset} [{args.split}, {len(ids)} images]: top-5 within {START_WITHIN_DEG:g} deg: "
        f"{args.view} view {out['top5_view']:.1f} %, renders by the camera turned onto the target "
        f"{out['top5_turned_renders']:.1f} % ({out['missed_in_view_only']} missed in the view only, "
        f"{out['missed_in_renders_only']} in the renders only)"
    )
    for lo, hi in zip(OFFSET_BINS[:-1], OFFSET_BINS[1:]):
        m = (origin_off >= lo) & (origin_off < hi)
        if m.any():
            row = [int(m.sum()), float(100 * shown[m].mean()), float(100 * turned[m].mean())]
            out["by_origin_offset_px"][f"{lo:g}-{hi:g}"] = row
            print(f"  origin {lo:g}-{hi:g} px off centre: {row[0]} images, view {row[1]:.1f} %, renders {row[2]:.1f} %")
    p = out["centroid_to_origin_px_p50_p90_max"]
    print(f"  the target's centroid lies {p[0]:.1f} / {p[1]:.1f} / {p[2]:.1f} px (median / p90 / max) from its origin")
    return out


if __name__ == "__main__":
    main()
