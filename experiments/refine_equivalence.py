"""The refiner's per-image answers on fixed images and fixed starts, to show that a change of its code leaves them
as they were (a refactoring's check), or to show what a change of its behaviour moved.

    .venv/bin/python experiments/refine_equivalence.py --out A.json [--images 200] [--noisy 40]
    .venv/bin/python experiments/refine_equivalence.py --compare A.json B.json

Images: the first ``--images`` test images of the paper-scale ``flight-1k`` and ``clean-3k`` recipes, and the first
``--noisy`` test images of ``gaussian-1`` and ``uncentered-3`` at scale 0.05, rendered as ``jaxpose synth``
renders them (the default sun, 4x MSAA, gaussian-1's sensor noise). These are the renderer's own images.

Starts: a stand-in for a classifier, fixed per image (``numpy.random.default_rng(image id)``): five labels of the
3000-label grid, the first the truth's own label (Algorithm 1) on 70 % of the images and a random one otherwise,
the other four random. Random starts send the refiner on to the flip retry and the global search, so every
strategy runs on some images. The refiner gets the labels' poses (target on the boresight at the label's range)
and moves them onto the target itself (``recentre``, its default).

``--compare`` prints, over the images both files hold, the largest rotation (deg) and translation (m) differences
of the answers, the largest score difference, and the images whose answer came from another source or whose
fallbacks differ; it exits 1 when an answer moved by more than ``--tolerance-deg``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

SETS = (("flight-1k", 1.0, "images"), ("clean-3k", 1.0, "images"), ("gaussian-1", 0.05, "noisy"))
SETS += (("uncentered-3", 0.05, "noisy"),)
STARTS = 5


def _images(name: str, scale: float, count: int):
    """Ids, images, true q and t of the first ``count`` test images of recipe ``name`` at ``scale``."""
    from jaxpose.datasets.recipes import get_recipe, recipe_poses
    from jaxpose.render import Lighting, Renderer, scene, sensor

    recipe = get_recipe(name)
    poses = recipe_poses(recipe, scale, 0)
    ids = np.flatnonzero(poses["split"] == "test")[:count]
    with Renderer(scene.tango(), lighting=Lighting(), samples=4) as renderer:
        images = renderer.render(poses["q"][ids], poses["t"][ids])
    if recipe.noise_variance > 0:
        images = sensor.gaussian_noise(images, recipe.noise_variance, seed=0, indices=ids)
    return ids, images, poses["q"][ids], poses["t"][ids]


def _starts(image_id: int, q_true, t_true, grid, labels):
    """Five label poses (the classifier stand-in of the module's docstring)."""
    import jax

    from jaxpose.pose.posegrid import assign_labels

    rng = np.random.default_rng(int(image_id))
    with jax.enable_x64(True):
        truth = int(np.asarray(assign_labels(q_true[None], np.linalg.norm(t_true)[None], grid))[0])
    picks = rng.integers(0, grid.num_labels, STARTS)
    if rng.random() < 0.7:
        picks[0] = truth
    return labels.q[picks], labels.t[picks]


def run(out: Path, images: int, noisy: int) -> None:
    from jaxpose.pose.posegrid import PoseGrid
    from jaxpose.refine import Refiner
    from jaxpose.render import scene

    grid = PoseGrid.preset("3000")
    labels = grid.labels()
    rows = []
    with Refiner(scene.tango()) as refiner:
        for name, scale, kind in SETS:
            count = images if kind == "images" else noisy
            if count <= 0:
                continue
            ids, imgs, q_true, t_true = _images(name, scale, count)
            t0 = time.perf_counter()
            for i, image, q, t in zip(ids, imgs, q_true, t_true, strict=True):
                q0, t0_ = _starts(i, q, t, grid, labels)
                res = refiner.refine(image, q0, t0_)
                rows.append(
                    {
                        "set": name,
                        "id": int(i),
                        "q": [float(x) for x in res.q],
                        "t": [float(x) for x in res.t],
                        "score": float(res.score),
                        "converged": bool(res.converged),
                        "best": int(res.best),
                        "tried": list(res.tried),
                        "source": res.source,
                    }
                )
            print(f"{name}: {len(ids)} images in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    out.write_text(json.dumps(rows, indent=0))


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        return 0.0 if np.all(np.isnan(a)) and np.all(np.isnan(b)) else float("inf")
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    b = b if a @ b >= 0 else -b
    return float(np.degrees(4 * np.arcsin(min(1.0, np.linalg.norm(a - b) / 2))))  # exact near 0, unlike arccos


def compare(a: Path, b: Path, tolerance_deg: float) -> int:
    rows_a = {(r["set"], r["id"]): r for r in json.loads(a.read_text())}
    rows_b = {(r["set"], r["id"]): r for r in json.loads(b.read_text())}
    keys = sorted(set(rows_a) & set(rows_b))
    worst_r = worst_t = worst_s = 0.0
    differ = []
    for key in keys:
        ra, rb = rows_a[key], rows_b[key]
        d_r = _angle_deg(ra["q"], rb["q"])
        d_t = float(np.nan_to_num(np.linalg.norm(np.subtract(ra["t"], rb["t"])), nan=0.0))
        worst_r, worst_t = max(worst_r, d_r), max(worst_t, d_t)
        worst_s = max(worst_s, abs(ra["score"] - rb["score"]))
        if d_r > tolerance_deg or ra["source"] != rb["source"] or ra["tried"] != rb["tried"]:
            differ.append((key, round(d_r, 4), ra["source"], rb["source"], ra["tried"], rb["tried"]))
    by_source = {}
    for key in keys:
        by_source[rows_a[key]["source"]] = by_source.get(rows_a[key]["source"], 0) + 1
    print(f"{len(keys)} images in both ({', '.join(f'{n} from {s}' for s, n in sorted(by_source.items()))})")
    print(f"largest differences: rotation {worst_r:.2e} deg, translation {worst_t:.2e} m, score {worst_s:.2e}")
    for row in differ:
        print("differs:", *row)
    return 1 if any(d[1] > tolerance_deg for d in differ) else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the answers here")
    parser.add_argument("--images", type=int, default=200, help="test images of flight-1k and of clean-3k")
    parser.add_argument("--noisy", type=int, default=40, help="test images of gaussian-1 and of uncentered-3")
    parser.add_argument("--compare", type=Path, nargs=2, metavar=("A", "B"))
    parser.add_argument("--tolerance-deg", type=float, default=1e-3)
    args = parser.parse_args(argv)
    if args.compare:
        return compare(*args.compare, args.tolerance_deg)
    if args.out is None:
        parser.error("give --out FILE.json (or --compare A B)")
    run(args.out, args.images, args.noisy)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
