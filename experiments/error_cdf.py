"""The refined answers' errors as distributions: the share of images within each E_R, folder by folder.

    .venv/bin/python experiments/error_cdf.py FOLDER [FOLDER ...] [--figure FILE.png] [--json FILE.json]

Each FOLDER is a ``jaxpose refine --out FOLDER`` folder; its ``summary.json`` holds every image's E_R
(``per_image``, from the dataset's true poses), so nothing is rendered or refined and the script runs on the
committed ``results/`` as they are. It prints, per folder, the share of images within 0.5 / 1 / 2 / 5 / 10 / 20
deg, and the median and the 90th and 99th percentiles of E_R. ``--figure`` draws the cumulative share against
E_R (log axis), one panel per test set (the summary's dataset, its recipe name), one curve per folder: where a
table's mean hides the tail, the curve shows how many images end within any angle.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np

from jaxpose.pipeline import SUMMARY

#: The angles (deg) at which the table gives the share of images within them.
WITHIN_DEG = (0.5, 1.0, 2.0, 5.0, 10.0, 20.0)
#: The percentiles the table gives.
PERCENTILES = (50, 90, 99)


def recipe_of(dataset: str) -> str:
    """A dataset folder's recipe: ``.../flight-1k-s1-seed0`` -> ``flight-1k`` (the name without its scale and seed
    suffix, the way ``jaxpose reproduce`` names them; a name without that suffix is kept whole)."""
    name = Path(dataset).name
    m = re.match(r"(.+?)-(s[0-9.]+|n[0-9]+)-seed[0-9]+$", name)
    return m.group(1) if m else name


def folder_errors(folder: Path) -> dict:
    """A refined folder's per-image E_R from its summary (deg; a NaN, an image without an answer, counts as 180
    deg), its name (the folder's, less the test set) and its test set's recipe."""
    path = folder / SUMMARY
    if not path.exists():
        raise SystemExit(f"error_cdf: {folder}: not a refined folder (no {SUMMARY})")
    s = json.loads(path.read_text())
    per = s.get("per_image")
    if not per or "E_R_deg" not in per:
        raise SystemExit(f"error_cdf: {path}: has no per-image errors (written by an older jaxpose)")
    err = np.nan_to_num(np.asarray(per["E_R_deg"], np.float64), nan=180.0)
    if err.size == 0:
        raise SystemExit(f"error_cdf: {path}: has no refined images")
    recipe = recipe_of(str(s.get("dataset", folder.name)))
    name = folder.name.removesuffix(f"-{recipe}")
    return {"folder": str(folder), "name": name, "recipe": recipe, "E_R_deg": err}


def distribution(err: np.ndarray) -> dict:
    """The share of ``err`` within each of :data:`WITHIN_DEG` and its :data:`PERCENTILES` (deg)."""
    return {
        "images": int(len(err)),
        "within": {f"{d:g}": float(np.mean(err <= d)) for d in WITHIN_DEG},
        "percentiles": {f"p{p}": float(np.percentile(err, p)) for p in PERCENTILES},
    }


def _figure(rows: list[dict], path: Path) -> None:
    """Cumulative share of images against E_R, one panel per test set, one curve per folder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recipes = list(dict.fromkeys(r["recipe"] for r in rows))
    fig, axes = plt.subplots(1, len(recipes), figsize=(5.2 * len(recipes), 4.0), squeeze=False, sharey=True)
    for ax, recipe in zip(axes[0], recipes, strict=True):
        for r in (r for r in rows if r["recipe"] == recipe):
            err = np.sort(np.maximum(r["E_R_deg"], 1e-3))  # a log axis: under 0.001 deg drawn at 0.001
            share = np.arange(1, len(err) + 1) / len(err)
            ax.step(err, 100 * share, where="post", label=f"{r['name']} ({len(err)} images)")
        for d in (1.0, 5.0):
            ax.axvline(d, color="grey", lw=0.6, ls=":")
        ax.set_xscale("log")
        ax.set_xlim(1e-2, 180)
        ax.set_ylim(0, 100)
        ax.set_xlabel("E_R of the refined pose [deg]")
        ax.set_title(recipe)
        ax.grid(True, which="major", lw=0.3, alpha=0.5)
        ax.legend(loc="lower right", fontsize=8)
    axes[0][0].set_ylabel("images within that E_R [%]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="error_cdf", description=__doc__.split("\n")[0])
    ap.add_argument("folders", type=Path, nargs="+", help="refined folders (jaxpose refine --out FOLDER)")
    ap.add_argument("--figure", type=Path, help="draw the cumulative share of images against E_R here")
    ap.add_argument("--json", type=Path, help="write the shares and percentiles here as well")
    args = ap.parse_args(argv)
    rows = [folder_errors(f) for f in args.folders]
    out = {"within_deg": list(WITHIN_DEG), "folders": {}}
    head = " ".join(f"<={d:g}" for d in WITHIN_DEG)
    print(f"{'folder':<62} images  E_R within [deg] {head} [%]   p50 / p90 / p99 [deg]")
    for r in rows:
        d = distribution(r["E_R_deg"])
        out["folders"][r["folder"]] = {"name": r["name"], "recipe": r["recipe"], **d}
        shares = " ".join(f"{100 * v:5.1f}" for v in d["within"].values())
        pcts = " / ".join(f"{v:.2f}" for v in d["percentiles"].values())
        print(f"{r['folder']:<62} {d['images']:>6}  {shares}   {pcts}")
    if args.figure:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        _figure(rows, args.figure)
        print(f"figure: {args.figure}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
