"""Two refined folders of the same images, image by image: which starts gave which answers?

    .venv/bin/python experiments/compare_refined.py FOLDER_A FOLDER_B DATASET [--within 2]

For two ``jaxpose refine --out FOLDER`` folders of one dataset (for example the same 1000 flight-1k images
refined from two classifiers' starts), on the images both hold: how many are within ``--within`` deg of the truth
in A only, in B only, in both and in neither; how many are more than 20 deg off in each; and where each folder's
answers came from (the starts themselves, the flip retry or the global search: a record's ``source``). The
means of ``jaxpose refine`` hide this: a handful of gross errors moves them by tenths of a degree.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jaxpose.datasets import store
from jaxpose.learn import metrics
from jaxpose.pipeline import RECORDS, answers, read_records

SOURCES = ("starts", "flips", "search")


def compare(a: dict, b: dict, q_true: np.ndarray, within: float = 2.0) -> dict:
    """Paired counts for records ``a`` and ``b`` (id -> record) against the true attitudes ``q_true`` (N, 4),
    indexed by id: on the ids both hold. An image without an answer (NaN pose) counts as 180 deg off."""
    ids = np.array(sorted(set(a) & set(b)), dtype=np.int64)
    if not len(ids):
        raise SystemExit("compare_refined: the two folders share no image")
    err = {}
    for name, recs in (("A", a), ("B", b)):
        _, q, _, found = answers([recs[i] for i in ids])
        # an image without an answer is the worst answer, as the refined summary scores it
        err[name] = np.where(found, metrics.rotation_error_deg(q_true[ids], q), 180.0)
    good_a, good_b = err["A"] < within, err["B"] < within
    return {
        "images": int(len(ids)),
        "within_deg": within,
        "A_only": int(np.sum(good_a & ~good_b)),
        "B_only": int(np.sum(good_b & ~good_a)),
        "both": int(np.sum(good_a & good_b)),
        "neither": int(np.sum(~good_a & ~good_b)),
        "beyond_20_deg": {"A": int(np.sum(err["A"] > 20)), "B": int(np.sum(err["B"] > 20))},
        "mean_deg": {"A": float(np.mean(err["A"])), "B": float(np.mean(err["B"]))},
        "source": {
            name: {s: sum(recs[i].get("source") == s for i in ids) for s in SOURCES}
            for name, recs in (("A", a), ("B", b))
        },
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="compare_refined", description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path, help="a refined folder (jaxpose refine --out FOLDER)")
    ap.add_argument("b", type=Path, help="another refined folder of the same dataset")
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--within", type=float, default=2.0, help="an answer this close to the truth (deg) is right")
    args = ap.parse_args(argv)
    try:
        ds = store.Dataset(args.dataset)
    except store.StoreError as e:
        raise SystemExit(f"compare_refined: error: {e}") from None
    recs = {}
    for name, folder in (("A", args.a), ("B", args.b)):
        recs[name] = read_records(folder / RECORDS)
        if not recs[name]:
            raise SystemExit(f"compare_refined: {folder / RECORDS}: no records")
    out = compare(recs["A"], recs["B"], ds.poses["q"], args.within)
    print(f"A = {args.a}, B = {args.b}: {out['images']} images both hold")
    print(
        f"  within {args.within:g} deg: A only {out['A_only']}, B only {out['B_only']}, both {out['both']}, "
        f"neither {out['neither']}"
    )
    print(
        f"  more than 20 deg off: A {out['beyond_20_deg']['A']}, B {out['beyond_20_deg']['B']}; mean E_R: "
        f"A {out['mean_deg']['A']:.2f} deg, B {out['mean_deg']['B']:.2f} deg"
    )
    for name in ("A", "B"):
        print(f"  answers of {name} from: " + ", ".join(f"{s} {n}" for s, n in out["source"][name].items()))
    return out


if __name__ == "__main__":
    main()
