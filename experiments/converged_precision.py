"""How far can a refinement's ``converged`` be trusted? Per refined folder, the converged answers that are wrong.

    .venv/bin/python experiments/converged_precision.py results/small/refine/* [--over 5 10] [--scores 0.85 0.9]
        [--figure FILE.png] [--json FILE.json]

A record counts as converged when its score is at least 0.8, half its edges lie within 1 px of their match and
its last step was small (docs/refinement.md). A look-alike (the target turned 90 or 180 degrees, a near-symmetric
view) can pass all three. For each ``jaxpose refine --out FOLDER`` folder, from its ``records.jsonl``
(the converged flag, the score) and its ``summary.json`` (each image's E_R, from the dataset's true poses): how
many answers are converged, their mean E_R, how many of them are more than each ``--over`` degrees off, and how
many answers within 2 deg were not called converged. Then, pooled over the clean folders (a noisy image's score
is another quantity, docs/refinement.md), what a stricter score threshold (``--scores``) would trade: wrong
converged answers removed against right ones lost. Nothing is rendered or refined: it reads the folders' files,
so it runs on the committed ``results/`` as they are. ``--figure`` draws each answer's score against its E_R.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from jaxpose.pipeline import RECORDS, SUMMARY, read_records

#: An answer this close to the truth (deg) is a right one.
RIGHT_DEG = 2.0


def folder_rows(folder: Path) -> dict:
    """A refined folder's answers: ids, E_R (deg, the summary's), scores and converged flags (the records'), and
    whether its images are noisy (the summary's dataset name)."""
    summary, records = folder / SUMMARY, read_records(folder / RECORDS)
    if not summary.exists() or not records:
        raise SystemExit(f"converged_precision: {folder}: not a refined folder (needs {SUMMARY} and {RECORDS})")
    s = json.loads(summary.read_text())
    per = s["per_image"]
    ids = np.asarray(per["id"], np.int64)
    missing = [int(i) for i in ids if int(i) not in records]
    if missing:
        raise SystemExit(f"converged_precision: {folder}: {len(missing)} images of {SUMMARY} have no record")
    return {
        "id": ids,
        "err": np.asarray(per["E_R_deg"], np.float64),
        "score": np.asarray([float(records[int(i)].get("score", np.nan)) for i in ids]),
        "converged": np.asarray([bool(records[int(i)].get("converged")) for i in ids]),
        "noisy": "gaussian" in Path(str(s.get("dataset", ""))).name,
    }


def precision(rows: dict, over=(5.0, 10.0)) -> dict:
    """Counts for one folder's (or a pool's) answers: converged, their mean E_R, converged beyond each of ``over``
    degrees, and answers within :data:`RIGHT_DEG` that were not converged (a NaN E_R counts as 180 deg)."""
    err, conv = np.nan_to_num(rows["err"], nan=180.0), rows["converged"]
    return {
        "images": int(len(err)),
        "converged": int(conv.sum()),
        "converged_mean_deg": float(err[conv].mean()) if conv.any() else None,  # None, not NaN: JSON has no NaN
        "converged_beyond": {f"{d:g}": int(np.sum(conv & (err > d))) for d in over},
        "right_not_converged": int(np.sum(~conv & (err < RIGHT_DEG))),
    }


def stricter(rows: dict, scores, over: float) -> list[dict]:
    """What requiring ``score >= s`` on top of the converged flag would do, for each ``s``: converged answers
    more than ``over`` deg off that it would remove, and converged answers within :data:`RIGHT_DEG` it would lose."""
    err, conv, score = np.nan_to_num(rows["err"], nan=180.0), rows["converged"], rows["score"]
    out = []
    for s in scores:
        dropped = conv & ~(score >= s)
        out.append(
            {
                "score": float(s),
                "wrong_removed": int(np.sum(dropped & (err > over))),
                "wrong_left": int(np.sum(conv & (score >= s) & (err > over))),
                "right_lost": int(np.sum(dropped & (err < RIGHT_DEG))),
            }
        )
    return out


def _figure(pool: dict, folders: int, path: Path, wrong_deg: float) -> None:
    """Score against E_R of the clean folders' pooled answers ``pool`` (from ``folders`` folders; an E_R under
    0.001 deg drawn at 0.001: a log axis), a dashed line at ``wrong_deg``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    err = np.maximum(np.nan_to_num(pool["err"], nan=180.0), 1e-3)
    for conv, colour, label in ((True, "tab:blue", "converged"), (False, "tab:orange", "not converged")):
        m = pool["converged"] == conv
        ax.scatter(pool["score"][m], err[m], s=4, alpha=0.4, color=colour, label=f"{label} ({m.sum()})")
    ax.set_yscale("log")
    ax.axhline(wrong_deg, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("score of the answer")
    ax.set_ylabel("E_R of the answer [deg]")
    ax.set_title(f"clean images of {folders} refined folders")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _pool(rows: list[dict]) -> dict:
    keys = ("id", "err", "score", "converged")
    if not rows:
        return {k: np.zeros(0, bool if k == "converged" else np.float64) for k in keys}
    return {k: np.concatenate([r[k] for r in rows]) for k in keys}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="converged_precision", description=__doc__.split("\n")[0])
    ap.add_argument("folders", type=Path, nargs="+", help="refined folders (jaxpose refine --out FOLDER)")
    ap.add_argument(
        "--over", type=float, nargs="+", default=[5.0, 10.0], help="a converged answer this far off is wrong"
    )
    ap.add_argument("--scores", type=float, nargs="*", default=[0.85, 0.9], help="stricter score thresholds to weigh")
    ap.add_argument("--figure", type=Path, help="draw score against E_R for the clean folders' answers")
    ap.add_argument("--json", type=Path, help="write the counts here as well")
    args = ap.parse_args(argv)
    folders = {str(f): folder_rows(f) for f in args.folders}
    out = {"over_deg": args.over, "right_deg": RIGHT_DEG, "folders": {}, "pooled": {}}
    beyond = " | ".join(f"converged > {d:g} deg" for d in args.over)
    print(
        f"| folder | images | converged | their mean E_R [deg] | {beyond} | within {RIGHT_DEG:g} deg, not converged |"
    )
    print("|---|---|---|---|" + "---|" * len(args.over) + "---|")

    def line(name: str, p: dict) -> None:
        share = 100.0 * p["converged"] / max(p["images"], 1)
        cells = " | ".join(str(p["converged_beyond"][f"{d:g}"]) for d in args.over)
        mean = "-" if p["converged_mean_deg"] is None else f"{p['converged_mean_deg']:.2f}"
        print(
            f"| {name} | {p['images']} | {p['converged']} ({share:.1f} %) | {mean} | {cells} "
            f"| {p['right_not_converged']} |"
        )

    for name, rows in folders.items():
        out["folders"][name] = precision(rows, args.over)
        line(name, out["folders"][name])
    for kind in ("clean", "noisy"):
        pool = [r for r in folders.values() if r["noisy"] == (kind == "noisy")]
        if pool:
            out["pooled"][kind] = precision(_pool(pool), args.over)
            line(f"all {kind} ({len(pool)} folders)", out["pooled"][kind])
    clean_folders = [r for r in folders.values() if not r["noisy"]]
    clean = _pool(clean_folders)
    if args.scores and len(clean["err"]):
        worst = max(args.over)
        out["stricter"] = stricter(clean, args.scores, worst)
        print(f"\nclean folders pooled, requiring a score on top of the converged flag (wrong: > {worst:g} deg off):")
        for s in out["stricter"]:
            print(
                f"  score >= {s['score']:g}: {s['wrong_removed']} wrong removed, {s['wrong_left']} wrong left, "
                f"{s['right_lost']} right (< {RIGHT_DEG:g} deg) lost"
            )
    if args.figure:
        _figure(clean, len(clean_folders), args.figure, max(args.over))
        print(f"figure: {args.figure}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
