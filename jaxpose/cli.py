"""The ``jaxpose`` command."""

from __future__ import annotations

import argparse
import json
import sys
import time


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


def build_parser() -> argparse.ArgumentParser:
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "samples", 1) < 1:
        parser.error(f"--samples must be >= 1, got {args.samples}")
    try:
        return args.func(args)
    except ValueError as err:
        print(f"jaxpose {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
