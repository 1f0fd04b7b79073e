"""net6 on the paper's 2619 training images and their boresight rolls: augmentation that renders nothing new.

A camera rolled about its optical axis sees the same scene turned about the principal point, so each training
image gives more images of exactly known pose (``jaxpose augment-roll``, :mod:`jaxpose.datasets.augment`). This
trains net6's protocol (level 18, the head, 40 epochs, model selection on clean-18's val split) on clean-18's
first 2619 training images plus ``copies`` rolled copies of each of them, for each count of copies given, and
tests every run on clean-18's own test split, untouched. No image beyond the paper's 2619 is rendered: the
training set holds the same information the paper's did, and the test set is the paper's. ::

    C=${JAXPOSE_CACHE:-$HOME/.cache/jaxpose}/datasets
    jaxpose synth clean-18 --scale 1 --out $C/clean-18-s1-seed0
    .venv/bin/python experiments/roll_augment.py $C/clean-18-s1-seed0 --copies 0 2 6 \\
        --trunk efficientnet-zoom efficientnet --out results/roll-augment

The rolled sets go to ``<BASE>-roll<copies>-first2619-seed<roll seed>`` beside BASE (``--sets`` elsewhere; 135 MB
a copy; a BASE with fewer training images rolls them all); runs train into
``OUT/runs/<trunk>-roll<copies>[-rollseed<r>][-seed<seed>]`` and resume there. Writes
``OUT/roll_augment[-rollseed<r>][-seed<seed>].md`` (the table) and ``.json``. With 0 copies a run is net6 exactly.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # learning_curve.py, beside this script

from learning_curve import (  # noqa: E402
    NET6_TRAIN,
    RESULT_COLUMNS,
    _shown,
    nearest_training_deg,
    result_cells,
    run_one,
)

from jaxpose.datasets import augment, store  # noqa: E402
from jaxpose.learn import TrainConfig  # noqa: E402
from jaxpose.learn.config import TRUNKS  # noqa: E402


def rolled_set(base: store.Dataset, copies: int, seed: int, sets: Path) -> store.Dataset:
    """``copies`` rolled copies of ``base``'s first 2619 training images (made once, then found)."""
    first = min(NET6_TRAIN, len(base.split_ids("train")))  # the images net6 trains on (all of a smaller set)
    path = sets / f"{base.path.name}-roll{copies}-first{first}-seed{seed}"
    return store.Dataset(augment.roll_augment(base.path, path, copies=copies, first=first, seed=seed)).check()


def table(rows: list[dict]) -> str:
    lines = [
        f"| trunk | rolled copies per image | training images | {RESULT_COLUMNS} |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['trunk']} | {r['copies']} | {r['train_images']} | {result_cells(r)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="roll_augment", description=__doc__.split("\n")[0])
    ap.add_argument("base", help="clean-18 (its train, val and test splits: net6's)")
    ap.add_argument("--copies", type=int, nargs="+", default=[0, 2, 6], help="rolled copies per training image")
    ap.add_argument("--trunk", nargs="+", default=["efficientnet-zoom"], choices=TRUNKS)
    ap.add_argument("--seed", type=int, default=0, help="seed of the training (the head's initialisation, batches)")
    ap.add_argument("--roll-seed", type=int, default=0, help="seed of the roll angles")
    ap.add_argument("--sets", help="folder for the rolled sets (default: beside BASE)")
    ap.add_argument("--out", default="results/roll-augment")
    args = ap.parse_args(argv)
    try:
        base = store.Dataset(args.base).check()
    except store.StoreError as e:
        raise SystemExit(f"roll_augment: error: {e}") from None
    if "18" not in base.levels:
        raise SystemExit("roll_augment: error: BASE needs labels at level 18 (the clean-18 recipe)")
    if any(c < 0 for c in args.copies):
        raise SystemExit("roll_augment: error: --copies must be >= 0")
    sets = Path(args.sets) if args.sets else base.path.parent
    out = Path(args.out)
    rolled = {c: rolled_set(base, c, args.roll_seed, sets) for c in args.copies if c}
    # how densely the training poses sample the test poses: the rolls add attitudes about the boresight
    extra = {c: (rolled[c], len(rolled[c])) if c else (base, 0) for c in args.copies}  # (set, its images used)
    nearest = {c: float(np.median(nearest_training_deg(base, *extra[c]))) for c in args.copies}
    rows = []
    for trunk in args.trunk:
        for c in args.copies:
            name = f"{trunk}-roll{c}" + (f"-rollseed{args.roll_seed}" if args.roll_seed and c else "")
            name += f"-seed{args.seed}" if args.seed else ""
            row = run_one(base, *extra[c], trunk, out / "runs" / name, args.seed, nearest[c])
            rows.append(row | {"copies": c})
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    command = _shown(" ".join(["experiments/roll_augment.py", *(argv if argv is not None else sys.argv[1:])]))
    meta = {
        "command": command,
        "base": _shown(base.path),
        "sets": {str(c): _shown(d.path) for c, d in rolled.items()},
        "roll_seed": args.roll_seed,
        "config": dataclasses.asdict(TrainConfig(level="18", seed=args.seed)) | {"trunk": args.trunk},
    }
    stem = "roll_augment" + (f"-rollseed{args.roll_seed}" if args.roll_seed else "")
    stem += f"-seed{args.seed}" if args.seed else ""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps({"rows": rows, **meta}, indent=1))
    (out / f"{stem}.md").write_text(f"`{command}`\n\n" + table(rows))
    print(table(rows), end="")
    print(f"wrote {out / f'{stem}.md'}")


if __name__ == "__main__":
    main()
