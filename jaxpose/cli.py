"""The ``jaxpose`` command."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _grids(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from jaxpose.posegrid import PRESETS, PoseGrid, quantisation_error

    names = args.levels or list(PRESETS)
    rows = []
    for name in tqdm(names, desc="pose-label grids", unit="level", file=sys.stderr):
        t0 = time.perf_counter()
        grid = PoseGrid.preset(name)
        grid.attitudes()  # sphere points (Thomson descent) and look-at attitudes
        uniform = quantisation_error(grid, samples=args.samples, seed=args.seed)
        roll_free = quantisation_error(grid, samples=args.samples, seed=args.seed, roll_free=True)
        rows.append(
            {
                "level": name,
                "labels": grid.num_labels,
                "radii_m": list(grid.radii),
                "n": grid.n,
                "m": grid.m,
                "floor_uniform_mean_deg": uniform["mean_deg"],
                "floor_uniform_max_deg": uniform["max_deg"],
                "floor_roll0_mean_deg": roll_free["mean_deg"],
                "seconds": time.perf_counter() - t0,
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"Nearest-label angle from {args.samples} random attitudes (the E_R floor of pure classification)")
    print("| level | labels | radii [m] | n | m | uniform SO(3): mean / max [deg] | roll 0: mean [deg] |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        radii = ", ".join(f"{x:g}" for x in r["radii_m"])
        print(
            f"| {r['level']} | {r['labels']} | {{{radii}}} | {r['n']} | {r['m']} | "
            f"{r['floor_uniform_mean_deg']:.2f} / {r['floor_uniform_max_deg']:.2f} | {r['floor_roll0_mean_deg']:.2f} |"
        )
    return 0


def _load_model(path: str | None, scale: float = 1.0):
    from jaxpose import scene

    return scene.tango() if path is None else scene.load(path, scale=scale)


def _montage(args: argparse.Namespace) -> int:
    import numpy as np

    from jaxpose import so3
    from jaxpose.camera import Camera
    from jaxpose.figures import montage, pose_caption
    from jaxpose.render import Renderer
    from jaxpose.sphere import sphere_points

    if args.locations < 1:
        raise ValueError(f"--locations must be >= 1, got {args.locations}")
    if any(r <= 0 for r in args.ranges):
        raise ValueError(f"--ranges must be positive metres, got {args.ranges}")
    model = _load_model(args.model, args.scale)
    camera = Camera.from_fov(args.size, args.size, args.fov)
    points = sphere_points(args.locations, seed=args.seed)
    rolls = np.deg2rad(args.roll_deg) * np.ones(len(points))
    q = np.asarray(so3.look_at(points, rolls))
    q = np.tile(q, (len(args.ranges), 1))
    t = np.repeat(np.array([[0.0, 0.0, r] for r in args.ranges]), len(points), axis=0)
    with Renderer(model, camera, samples=args.msaa) as renderer:
        images = renderer.render(q, t)
    captions = [pose_caption(a, b) for a, b in zip(q, t, strict=True)]
    title = f"{model.name}: {len(points)} camera locations x ranges {', '.join(f'{r:g}' for r in args.ranges)} m"
    out = montage(images, captions, args.out, cols=args.cols or len(points), title=title)
    print(out)
    return 0


def _synth(args: argparse.Namespace) -> int:
    from jaxpose import datasets
    from jaxpose.camera import Camera

    # Everything that can be wrong is checked here, before any sphere is solved or image rendered.
    recipe = datasets.get_recipe(args.recipe, n=args.n, m=args.m, radii=args.radii)
    camera = Camera.from_fov(args.size, args.size, args.fov)
    datasets.scaled_n(recipe.n or 2, args.scale)
    if args.num_shards < 1 or not (0 <= args.shard < args.num_shards):
        raise ValueError(f"need 0 <= --shard < --num-shards, got --shard {args.shard} --num-shards {args.num_shards}")
    from jaxpose.render import Lighting

    lighting = Lighting(sun=tuple(args.sun), frame=args.sun_frame, ambient=args.ambient)
    model = _load_model(args.model, args.model_scale)
    out = datasets.synthesize(
        recipe,
        args.out,
        scale=args.scale,
        model=model,
        camera=camera,
        lighting=lighting,
        samples=args.msaa,
        seed=args.seed,
        shard=args.shard,
        num_shards=args.num_shards,
        shard_size=args.shard_size,
        processes=args.processes,
    )
    done = (out / "manifest.json").exists()
    print(f"{out}" + ("" if done else "  (this part is done; the manifest appears when every --shard has run)"))
    return 0


def _merge(args: argparse.Namespace) -> int:
    from jaxpose import store

    print(store.merge(args.dir))
    return 0


def _verify(args: argparse.Namespace) -> int:
    from jaxpose import store

    problems = store.verify(args.dir)
    for p in problems:
        print(p)
    if not problems:
        m = store.Dataset(args.dir).manifest
        print(f"{args.dir}: OK ({m['count']} images in {len(m['shards'])} shards, splits {m['splits']})")
    return 1 if problems else 0


def _export_speed(args: argparse.Namespace) -> int:
    from jaxpose import speed

    print(speed.export_speed(args.dir, args.out, splits=args.splits))
    return 0


def _import_speed(args: argparse.Namespace) -> int:
    from jaxpose import speed

    print(speed.import_speed(args.dir, args.out, levels=args.levels, seed=args.seed))
    return 0


def _train(args: argparse.Namespace) -> int:
    from jaxpose import store, train

    if args.distributed:
        import jax

        jax.distributed.initialize()  # coordinator and process ids from the environment (Slurm, GKE, ...)
    level, flip, max_train = args.level, args.flip, args.max_train
    if args.net:
        from jaxpose.experiments import NETS

        net = NETS[args.net]  # the paper's level, flips and training counts (paper scale)
        if len(args.datasets) != len(net.train):
            recipes = " ".join(r for r, _ in net.train)
            raise ValueError(
                f"--net {args.net} trains on {len(net.train)} dataset(s) ({recipes}), got {len(args.datasets)}"
            )
        level, flip = net.level, net.flip or flip
        max_train = max_train or [c for _, c in net.train]
    config = train.TrainConfig(
        level=level,
        trunk=args.trunk,
        trunk_weights=args.trunk_weights,
        hidden=tuple(args.hidden),
        dropout=args.dropout,
        epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        weight_decay=args.weight_decay,
        flip=flip,
        train_trunk=args.train_trunk,
        seed=args.seed,
    )
    datasets = [store.Dataset(d) for d in args.datasets]
    counts = max_train or [None] * len(datasets)
    if len(counts) != len(datasets):
        raise ValueError(f"--max-train needs one count per dataset ({len(datasets)}), got {len(counts)}")
    # --net selects on its first training set, as `jaxpose reproduce` does (net5: clean, not gaussian-1)
    val = [store.Dataset(d) for d in args.val] if args.val else datasets[:1] if args.net else datasets
    summary = train.train(list(zip(datasets, counts, strict=True)), [(d, None) for d in val], config, args.out)
    print(json.dumps({k: summary[k] for k in ("best_epoch", "best_val_accuracy", "train_images", "trunk")}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from jaxpose import store, train

    r = train.evaluate(args.run, store.Dataset(args.dataset), args.split, k=args.topk)
    top = f"top{args.topk}"
    print(
        f"{args.dataset} [{args.split}, {r['images']} images, level {r['level']}]: accuracy {r['accuracy']:.4f}, "
        f"macro F-measure {r['macro_f1']:.4f}"
    )
    for name in ("argmax", top):
        print(f"  {name:>7}: mean E_R {r[name]['E_R_deg']['mean']:.2f} deg, mean E_T {r[name]['E_T_m']['mean']:.3f} m")
    print(f"  high confidence (top-1/top-2 > 2): {100 * r['confidence']['high_fraction']:.1f} % of images")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from jaxpose.reproduce import reproduce

    t0 = time.perf_counter()
    res = reproduce(
        args.scale, args.out, trunk=args.trunk, trunk_weights=args.trunk_weights, nets=tuple(args.nets or ()) or None
    )
    print(f"\nreport: {Path(args.out) / 'report.md'}  ({(time.perf_counter() - t0) / 60:.1f} min)")
    t2 = res["type2"]
    if "net6" in t2:
        print(f"net6 accuracy on clean-18: {100 * t2['net6']['clean-18']['accuracy']:.1f} % (paper 99.4 %)")
    for name, recipe, paper in (
        ("net7", "clean-648", "22.91 deg / 0.53 m"),
        ("net8", "clean-3k", "11.94 deg / 0.12 m"),
    ):
        if name in t2:
            r = t2[name][recipe]
            print(
                f"{name} on {recipe}: E_R {r['argmax']['E_R_deg']['mean']:.2f} deg"
                f" / E_T {r['argmax']['E_T_m']['mean']:.2f} m"
                f" (top-5 mean {r['top5']['E_R_deg']['mean']:.2f} deg), paper {paper}"
            )
    return 0


def _count(text: str) -> int | None:
    """A --max-train value: a non-negative count, or ``all`` (None: the whole train split)."""
    if text == "all":
        return None
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a count or 'all', got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a count >= 0 or 'all', got {n}")
    return n


def build_parser() -> argparse.ArgumentParser:
    from jaxpose.experiments import NETS
    from jaxpose.render import DEFAULT_SUN
    from jaxpose.train import TRUNKS

    parser = argparse.ArgumentParser(prog="jaxpose", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser(
        "grids",
        aliases=["demo"],
        help="the paper's pose-label grids and their quantisation error (the E_R floor)",
    )
    g.add_argument("levels", nargs="*", help="presets to show (default: all of 6 18 648 3000 15000)")
    g.add_argument("--samples", type=int, default=100_000, help="random attitudes per level (default 100000)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--json", action="store_true", help="print JSON instead of a Markdown table")
    g.set_defaults(func=_grids)

    m = sub.add_parser("montage", help="render a model at several poses and ranges into one captioned PNG")
    m.add_argument("--model", help="mesh file (OBJ/glTF/PLY/STL...); default: the procedural Tango")
    m.add_argument("--scale", type=float, default=1.0, help="file units to metres (default 1)")
    m.add_argument("--out", default="montage.png", help="PNG to write (default montage.png)")
    m.add_argument("--ranges", type=float, nargs="+", default=[3.0, 6.0, 9.0], help="ranges in metres")
    m.add_argument("--locations", type=int, default=6, help="camera locations per range (Thomson points)")
    m.add_argument("--roll-deg", type=float, default=0.0, help="boresight roll of every image")
    m.add_argument("--size", type=int, default=227, help="image side in pixels (default 227)")
    m.add_argument("--fov", type=float, default=31.5, help="field of view in degrees (default 31.5)")
    m.add_argument("--msaa", type=int, default=4, help="MSAA samples (0: none)")
    m.add_argument("--cols", type=int, default=0, help="columns (default: one per location)")
    m.add_argument("--seed", type=int, default=0)
    m.set_defaults(func=_montage)

    y = sub.add_parser("synth", help="build one of the paper's datasets (resumable; shards for many processes)")
    y.add_argument("recipe", help="clean, clean-18, clean-648, clean-3k, gaussian-1/5/10, uncentered-1/2/3, ...")
    y.add_argument("--out", help="dataset folder (default: $JAXPOSE_CACHE/datasets/<recipe>-s<scale>-seed<seed>)")
    y.add_argument("--scale", type=float, default=1.0, help="fraction of the camera locations (default 1: paper)")
    y.add_argument("--model", help="mesh file; default: the procedural Tango")
    y.add_argument("--model-scale", type=float, default=1.0, help="mesh file units to metres")
    y.add_argument("--n", type=int, help="override the recipe's camera locations per sphere")
    y.add_argument("--m", type=int, help="override the recipe's rolls per location")
    y.add_argument("--radii", type=float, nargs="+", help="override the recipe's ranges (m)")
    y.add_argument("--size", type=int, default=227, help="image side in pixels (default 227)")
    y.add_argument("--fov", type=float, default=31.5, help="field of view in degrees (default 31.5)")
    y.add_argument("--msaa", type=int, default=4, help="MSAA samples (default 4; 0: none)")
    y.add_argument("--sun", type=float, nargs=3, default=list(DEFAULT_SUN), help="direction toward the sun")
    y.add_argument("--sun-frame", choices=["body", "camera"], default="body", help="frame of --sun (default body)")
    y.add_argument("--ambient", type=float, default=0.08, help="ambient light (default 0.08)")
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--shard", type=int, default=0, help="this writer's index (with --num-shards)")
    y.add_argument("--num-shards", type=int, default=1, help="number of writers sharing the work")
    y.add_argument("--shard-size", type=int, default=1000, help="images per shard file (default 1000)")
    y.add_argument("--processes", type=int, help="render processes (default: one per core)")
    y.set_defaults(func=_synth)

    g2 = sub.add_parser("merge", help="merge the parts of writers whose shards were gathered into one folder")
    g2.add_argument("dir")
    g2.set_defaults(func=_merge)

    t = sub.add_parser("train", help="train a pose classifier on cached frozen-trunk features (resumable)")
    t.add_argument("datasets", nargs="+", help="dataset folders to train on (their train splits)")
    t.add_argument(
        "--net",
        choices=["net1", "net2", "net3", "net4", "net5", "net6", "net7", "net8", "net8-15000"],
        help="the paper's network: sets --level, --flip and --max-train",
    )
    t.add_argument("--out", required=True, help="run folder (checkpoints, metrics.jsonl, summary.json)")
    t.add_argument("--level", default="18", help="label level (6, 18, 648, 3000, 15000)")
    t.add_argument("--trunk", default="efficientnet", choices=list(TRUNKS))
    t.add_argument("--trunk-weights", help="AlexNet weights (.pth torchvision or bvlc .npy); default random")
    t.add_argument("--train-trunk", action="store_true", help="train AlexNet end to end instead of frozen")
    t.add_argument("--hidden", type=int, nargs="*", default=[2048])
    t.add_argument("--dropout", type=float, default=0.1)
    t.add_argument("--epochs", type=int, default=40)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--weight-decay", type=float, default=1e-4)
    t.add_argument("--flip", action="store_true", help="horizontal-flip augmentation")
    t.add_argument(
        "--max-train", type=_count, nargs="*", help="at most this many training images per dataset ('all': no limit)"
    )
    t.add_argument(
        "--val",
        nargs="+",
        help="datasets whose val splits select the model (default: the training ones; the first with --net)",
    )
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--distributed", action="store_true", help="jax.distributed.initialize() first (multi-host)")
    t.set_defaults(func=_train)

    ev = sub.add_parser("eval", help="the paper's metrics of a trained run on a dataset split")
    ev.add_argument("run")
    ev.add_argument("dataset")
    ev.add_argument("--split", default="test")
    ev.add_argument("--topk", type=int, default=5)
    ev.add_argument("--json", help="also write every number to this JSON file")
    ev.set_defaults(func=_eval)

    rp = sub.add_parser("reproduce", help="the paper's experiments end to end, with a report")
    rp.add_argument("--scale", default="small", choices=["tiny", "small", "paper"])
    rp.add_argument("--out", default="results/small", help="report folder (default results/small)")
    rp.add_argument("--trunk", choices=list(TRUNKS), help="default: efficientnet (pixels at tiny scale)")
    rp.add_argument("--trunk-weights", help="AlexNet weights file, with --trunk alexnet")
    rp.add_argument(
        "--nets", nargs="+", choices=list(NETS), help="run only these networks (default: all of the scale's)"
    )
    rp.set_defaults(func=_reproduce)

    v = sub.add_parser("verify", help="check every checksum and count of a dataset folder")
    v.add_argument("dir")
    v.set_defaults(func=_verify)

    e = sub.add_parser("export-speed", help="write a dataset as PNGs + SPEED-style JSON labels")
    e.add_argument("dir")
    e.add_argument("out")
    e.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    e.set_defaults(func=_export_speed)

    i = sub.add_parser("import-speed", help="read a SPEED-layout folder (images + JSON) as a jaxpose dataset")
    i.add_argument("dir")
    i.add_argument("out")
    i.add_argument("--levels", nargs="*", default=["3000"], help="label levels to assign (default 3000)")
    i.add_argument("--seed", type=int, default=0)
    i.set_defaults(func=_import_speed)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "samples", 1) < 1:
        parser.error(f"--samples must be >= 1, got {args.samples}")
    try:
        return args.func(args)
    except (ValueError, RuntimeError) as err:
        print(f"jaxpose {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
