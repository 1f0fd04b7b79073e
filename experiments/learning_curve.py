"""net6's test accuracy against its number of training images: the paper's 2619, then more renders of the recipe.

The paper trains net6 on 2619 images of clean-18. A renderer makes as many as one asks for, so how much of
net6's remaining error is the training set's size? This trains net6's protocol (level 18, the head, 40 epochs,
model selection on clean-18's val split) on clean-18's 2619 training images plus ``extra`` training images of a
second set rendered from the same recipe with other camera locations (another seed), for each count given, and
tests every run on clean-18's own test split: the paper's test set, untouched. ::

    C=${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets
    jaxpose synth clean-18 --scale 1 --out $C/clean-18-s1-seed0
    jaxpose synth clean-18 --n 8000 --seed 1 --out $C/clean-18-n8000-seed1
    .venv/bin/python experiments/learning_curve.py $C/clean-18-s1-seed0 $C/clean-18-n8000-seed1 \\
        --extra 0 2381 7381 14400 --trunk efficientnet-zoom efficientnet --out results/learning-curve

Writes ``OUT/learning_curve.md`` (the table), ``.json`` and ``.png`` (``learning_curve-seed<seed>.*`` for a seed
other than 0); each run trains into ``OUT/runs/<trunk>-<extra>[-seed<seed>]`` and resumes there when interrupted.
The extra set's poses lie on another Thomson sphere (seed 1), so none of them is a test pose; only its train
split is drawn from. With ``extra`` = 0 a run is net6 exactly (the paper's protocol, or the ``efficientnet-zoom``
variant).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from jaxpose.datasets import store
from jaxpose.learn import TrainConfig, metrics, train
from jaxpose.learn.config import TRUNKS
from jaxpose.learn.evaluation import evaluate
from jaxpose.learn.run import RunFolder

NET6_TRAIN = 2619  # the paper's training images for net6 (jaxpose.paper.nets.NETS["net6"])


def _shown(path) -> str:
    """A path or command as the files show it: the home folder as ``~``, so nothing names this machine's user."""
    return str(path).replace(str(Path.home()), "~")


def shared_poses(base: store.Dataset, extra: store.Dataset, tol_deg: float = 1e-3) -> int:
    """How many of ``extra``'s training poses are (within ``tol_deg`` and 1 mm) a pose of ``base``."""
    q_held, t_held = base.poses["q"], base.poses["t"]
    ids = extra.split_ids("train")
    q, t = extra.poses["q"][ids], extra.poses["t"][ids]
    count = 0
    for s in range(0, len(ids), 512):
        same_t = np.linalg.norm(t[s : s + 512, None, :] - t_held[None], axis=-1) < 1e-3
        angle = metrics.rotation_error_deg(q[s : s + 512, None, :], q_held[None])
        count += int(np.sum(np.any(same_t & (angle < tol_deg), axis=1)))
    return count


def nearest_training_deg(base: store.Dataset, extra: store.Dataset, count: int) -> np.ndarray:
    """For each of ``base``'s test poses, the angle (deg) to the nearest training pose at its range, among
    ``base``'s first 2619 training images and ``extra``'s first ``count``: how densely training samples the test."""
    sets = [(base, base.split_ids("train")[:NET6_TRAIN]), (extra, extra.split_ids("train")[:count])]
    q = np.concatenate([d.poses["q"][i] for d, i in sets])
    r = np.concatenate([np.linalg.norm(d.poses["t"][i], axis=1) for d, i in sets])
    test = base.split_ids("test")
    q_test, r_test = base.poses["q"][test], np.linalg.norm(base.poses["t"][test], axis=1)
    out = np.full(len(test), np.inf)
    for radius in np.unique(np.round(r_test, 6)):
        mine, theirs = np.abs(r_test - radius) < 1e-6, np.abs(r - radius) < 1e-6
        if theirs.any():
            out[mine] = metrics.rotation_error_deg(q_test[mine][:, None, :], q[theirs][None]).min(axis=1)
    return out


def run_one(
    base: store.Dataset, extra: store.Dataset, count: int, trunk: str, out: Path, seed: int, nearest_deg: float
) -> dict:
    """Train net6's protocol on ``base``'s first 2619 training images and ``extra``'s first ``count``; test.
    ``nearest_deg``: the median of :func:`nearest_training_deg` for ``count``, which the row carries."""
    config = TrainConfig(level="18", trunk=trunk, seed=seed)
    sources = [(base, NET6_TRAIN)] + ([(extra, count)] if count else [])
    summary = train(sources, [(base, None)], config, out)
    report = evaluate(out, base, "test")
    return {
        "trunk": trunk,
        "extra": int(count),
        "train_images": int(summary["train_images"]),
        "val_accuracy": float(summary["best_val_accuracy"]),
        "test_accuracy": float(report["accuracy"]),
        "test_f_measure": float(report["macro_f1"]),
        "test_errors": int(np.sum(np.asarray(report["predicted"]) != base.labels("18")[report["ids"]])),
        "test_images": int(report["images"]),
        "nearest_training_deg_median": nearest_deg,
        # the epochs' own time, from the run's metrics: the same whether the run was trained now or resumed
        "train_seconds": float(sum(r["seconds"] for r in RunFolder(out).metrics())),
        "run": _shown(out),
    }


#: The columns every net6 run's row ends with (this script's table and roll_augment.py's).
RESULT_COLUMNS = (
    "val accuracy [%] | test accuracy [%] | test errors | macro F [%] | "
    "test pose to nearest training pose, median [deg] | training [s]"
)


def result_cells(r: dict) -> str:
    """A run's row's cells under :data:`RESULT_COLUMNS`."""
    return (
        f"{100 * r['val_accuracy']:.1f} | {100 * r['test_accuracy']:.1f} | {r['test_errors']} / {r['test_images']} | "
        f"{100 * r['test_f_measure']:.1f} | {r['nearest_training_deg_median']:.2f} | {r['train_seconds']:.0f}"
    )


def table(rows: list[dict]) -> str:
    lines = [f"| trunk | training images (clean-18 + extra) | {RESULT_COLUMNS} |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['trunk']} | {r['train_images']} ({NET6_TRAIN} + {r['extra']}) | {result_cells(r)} |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict], path: Path, paper: float = 0.994) -> None:
    from jaxpose.paper.figures import pyplot, save

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for trunk in dict.fromkeys(r["trunk"] for r in rows):
        mine = sorted((r for r in rows if r["trunk"] == trunk), key=lambda r: r["train_images"])
        ax.plot([r["train_images"] for r in mine], [100 * r["test_accuracy"] for r in mine], "o-", label=trunk)
    ax.plot([NET6_TRAIN], [100 * paper], "k*", ms=10, label=f"paper ({NET6_TRAIN} images)")
    ax.axhline(100 * paper, color="k", ls=":", lw=0.8)
    ax.set_xscale("log")
    ticks = sorted({r["train_images"] for r in rows})
    ax.set_xticks(ticks, [f"{t:,}" for t in ticks])
    ax.minorticks_off()
    ax.set_xlabel("training images (clean-18's first 2619, then more renders of the recipe)", fontsize=8)
    ax.set_ylabel("clean-18 test accuracy [%]")
    ax.set_title("net6: test accuracy against training images", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    save(fig, path, dpi=120)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="learning_curve", description=__doc__.split("\n")[0])
    ap.add_argument("base", help="clean-18 (its train, val and test splits: net6's)")
    ap.add_argument("extra", help="more clean-18 renders (another seed); its train split is drawn from")
    ap.add_argument("--extra", dest="counts", type=int, nargs="+", default=[0, 2381, 7381, 14400])
    ap.add_argument("--trunk", nargs="+", default=["efficientnet-zoom"], choices=TRUNKS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/learning-curve")
    args = ap.parse_args(argv)
    try:
        base, extra = store.Dataset(args.base).check(), store.Dataset(args.extra).check()
    except store.StoreError as e:
        raise SystemExit(f"learning_curve: error: {e}") from None
    if "18" not in base.levels or "18" not in extra.levels:
        raise SystemExit("learning_curve: error: both datasets need labels at level 18 (the clean-18 recipe)")
    have = len(extra.split_ids("train"))
    if any(c < 0 or c > have for c in args.counts):
        raise SystemExit(f"learning_curve: error: --extra counts must lie in 0..{have} ({args.extra}'s train split)")
    shared = shared_poses(base, extra)
    if shared:
        raise SystemExit(
            f"learning_curve: error: {shared} of {args.extra}'s training poses are poses of {args.base}; "
            "render the extra set with another seed"
        )
    out = Path(args.out)
    # the training poses' density depends on the count alone, not on the trunk: once per count
    nearest = {c: float(np.median(nearest_training_deg(base, extra, c))) for c in args.counts}
    rows = []
    for trunk in args.trunk:
        for count in args.counts:
            name = f"{trunk}-{count}" + (f"-seed{args.seed}" if args.seed else "")
            rows.append(run_one(base, extra, count, trunk, out / "runs" / name, args.seed, nearest[count]))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    command = _shown(" ".join(["experiments/learning_curve.py", *(argv if argv is not None else sys.argv[1:])]))
    meta = {
        "command": command,
        "base": _shown(base.path),
        "extra": _shown(extra.path),
        "config": dataclasses.asdict(TrainConfig(level="18", seed=args.seed)) | {"trunk": args.trunk},
    }
    stem = "learning_curve" + (f"-seed{args.seed}" if args.seed else "")
    (out / f"{stem}.json").write_text(json.dumps({"rows": rows, **meta}, indent=1))
    (out / f"{stem}.md").write_text(f"`{command}`\n\n" + table(rows))
    figure(rows, out / f"{stem}.png")
    print(table(rows), end="")
    print(f"wrote {out / f'{stem}.md'}, {out / f'{stem}.png'}")


if __name__ == "__main__":
    main()
