"""The Markdown report of a reproduction: every number comes from the results dictionary of
:func:`jaxpose.paper.reproduce.reproduce`, one function per section, tables through :func:`table`."""

from __future__ import annotations

import re

import numpy as np

from jaxpose.paper.nets import PAPER, PEERS, TYPE1_TESTS

__all__ = ["render_report", "table"]


def _pct(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def _f(x, d=2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def table(header, rows) -> str:
    """A Markdown table: a header row, the ``|---|`` rule and one line per row (cells as given; empty cells
    are written ``| |``)."""

    def line(cells):
        return re.sub(r"\|  (?=\|)", "| ", "| " + " | ".join(str(c) for c in cells) + " |")

    return "\n".join([line(header), "|" + "---|" * len(header), *(line(r) for r in rows)])


def _header(res: dict) -> list[str]:
    t = res["trunk"]
    weights = next((r["trunk"]["weights"] for r in res["runs"].values() if r.get("trunk")), "end to end")
    return [
        f"# jaxpose reproduction of Sharma, Beierle & D'Amico (2018), scale `{res['scale']}`\n",
        f"Date {res['date']}; {res['versions']['platform']}; devices {', '.join(res['versions']['devices'])}.\n",
        f"**Trunk:** `{t}` with weights: {weights}. The paper's ImageNet AlexNet weights are not available on this "
        "machine (no model hub), so every number below comes from this trunk, not from the paper's AlexNet; "
        "the trunk comparison at the end shows the others that ran.\n",
        "**Data:** rendered by jaxpose (procedural Tango, moderngl EGL), not the paper's renderer; "
        "`imitation-25` is a stand-in for the PRISMA flight images (simulated HCW trajectory).\n",
    ]


def _type1(res: dict) -> list[str]:
    t1 = res["type1"]
    if not t1:
        return []

    def rows(key):
        return [[n, *(_pct(t1[n][d][key]) for d in TYPE1_TESTS)] for n in t1]

    return [
        "## Type 1: classification accuracy [%] (6 labels) on each test split\n",
        table(["net", *TYPE1_TESTS], rows("accuracy")),
        "\nMacro F-measure [%]:\n",
        table(["net", *TYPE1_TESTS], rows("macro_f1")),
        "\n![Type 1 accuracy](type1_accuracy.png)\n",
        "The paper's figure shows accuracy falling with noise, net5 (trained with some noise) holding up best "
        "on the noisy sets, and more training images helping (net1 > net4).\n",
    ]


def _net6(res: dict) -> list[str]:
    if "net6" not in res["type2"]:
        return []
    a = res["type2"]["net6"]["clean-18"]
    rows = [
        ["accuracy [%]", _pct(a["accuracy"]), _pct(PAPER["net6_accuracy"])],
        ["macro F-measure [%]", _pct(a["macro_f1"]), "-"],
    ]
    return [
        "## net6 on clean-18 (18 labels)\n",
        table(["", "jaxpose", "paper"], rows) + "\n",
        "![t-SNE of net6's penultimate layer by range](net6_tsne.png)\n",
    ]


def _top(r: dict) -> str:
    return next(k for k in r if k.startswith("top"))


def _type2(res: dict) -> list[str]:
    t2, rows = res["type2"], []
    for name, recipe, paper in (
        ("net7", "clean-648", PAPER["net7_clean648"]),
        ("net8", "clean-3k", PAPER["net8_clean3k"]),
        ("net8-15000", "clean-3k", PAPER["net8_clean3k"]),
    ):
        if name in t2 and recipe in t2[name]:
            r = t2[name][recipe]
            top = _top(r)
            rows.append(
                [
                    f"{name} on {recipe}",
                    _pct(r["accuracy"]),
                    _f(r["argmax"]["E_R_deg"]["mean"]),
                    _f(r["argmax"]["E_T_m"]["mean"], 3),
                    _f(r[top]["E_R_deg"]["mean"]),
                    _f(r[top]["E_T_m"]["mean"], 3),
                    f"{_pct(paper['accuracy'])} / {_f(paper['E_R_deg'])} / {_f(paper['E_T_m'], 2)}",
                ]
            )
    if not rows:
        return []
    header = [
        "net on set",
        "accuracy [%]",
        "E_R arg-max [deg]",
        "E_T arg-max [m]",
        "E_R top-5 mean [deg]",
        "E_T top-5 mean [m]",
        "paper: acc / E_R / E_T",
    ]
    return [
        "## Type 2: pose accuracy on the test splits\n",
        table(header, rows),
        "\nArg-max is the paper's estimate (the most probable label's pose); the top-5 mean is jaxpose's "
        "(probability-weighted quaternion mean and expected range of the five most probable labels).\n",
    ]


def _error_cells(e_r: dict, e_t: dict) -> list[str]:
    return [_f(e_r[k]) for k in ("mean", "min", "max", "std")] + [_f(e_t[k], 3) for k in ("mean", "min", "max", "std")]


def _imitation(res: dict) -> list[str]:
    t2, rows = res["type2"], []
    for name in ("net7", "net8", "net8-15000"):
        if name in t2 and "imitation-25" in t2[name]:
            r = t2[name]["imitation-25"]
            for est in ("argmax", _top(r)):
                rows.append([f"{name} {est}", *_error_cells(r[est]["E_R_deg"], r[est]["E_T_m"]), "100.0"])
                hc = r[est]["high_confidence"]
                rows.append(
                    [
                        f"{name} {est}, high confidence",
                        *_error_cells(hc["E_R_deg"], hc["E_T_m"]),
                        _pct(r["confidence"]["high_fraction"]),
                    ]
                )
    if not rows:
        return []
    p = PAPER

    def paper_row(method, e_r, e_t, available):
        return [method, _f(e_r), "", "", "", _f(e_t), "", "", "", available]

    rows += [
        paper_row("paper net8", p["net8_imitation"]["E_R_deg"], p["net8_imitation"]["E_T_m"], "100"),
        paper_row(
            "paper net8 high confidence",
            p["net8_imitation_high"]["E_R_deg"],
            p["net8_imitation_high"]["E_T_m"],
            _pct(p["net8_imitation_high"]["availability"]),
        ),
        paper_row(
            "paper SVD (features), high confidence",
            p["svd_high"]["E_R_deg"],
            p["svd_high"]["E_T_m"],
            _pct(p["svd_high"]["availability"]),
        ),
        paper_row("paper EPnP + RANSAC", p["epnp_ransac"]["E_R_deg"], p["epnp_ransac"]["E_T_m"], ""),
    ]
    header = ["method", "E_R mean", "E_R min", "E_R max", "E_R std"]
    header += ["E_T mean", "E_T min", "E_T max", "E_T std", "available [%]"]
    out = [
        "## imitation-25 (stand-in for the flight images): the paper's comparison table\n",
        table(header, rows) + "\n",
    ]
    for kind in ("high", "low"):
        fig = f"imitation_{kind}_confidence.png"
        if fig in res["figures"]:
            out.append(f"![net8 {kind}-confidence solutions]({fig})\n")
        elif "imitation-25" in t2.get("net8", {}):
            out.append(f"net8 gave no {kind}-confidence solution on imitation-25.\n")
    return out


def _refined(res: dict) -> list[str]:
    """Refined poses next to the arg-max labels they start from, with the ESA score; what E_T means on each set."""
    ref, t2, rows = res.get("refined") or {}, res["type2"], []
    for name, sets in ref.items():
        for recipe, s in sets.items():
            e, c = s["E_R_deg"], s["converged_only"]["E_R_deg"]
            arg = s.get("argmax") or t2.get(name, {}).get(recipe, {}).get("argmax", {})
            rows.append(
                [
                    f"{name} on {recipe}",
                    s["images"],
                    _f(arg.get("E_R_deg", {}).get("mean", float("nan"))),
                    _f(e["mean"]),
                    _f(e["median"]),
                    _f(e["p90"]),
                    f"{_pct(e['below_1'])} / {_pct(e['below_2'])} / {_pct(e['below_5'])}",
                    _f(arg.get("E_T_m", {}).get("mean", float("nan")), 3),
                    _f(s["E_T_m"]["mean"], 3),
                    _f(100 * s["E_T_relative"]["mean"]),
                    _f(s["esa"]["spec2019"]["score"], 4),
                    f"{_pct(s['converged'])} ({_f(c['mean'])})",
                    _f(s["seconds_per_image"]),
                ]
            )
    if not rows:
        return []
    header = [
        "net, top-k refined, on set",
        "images",
        "E_R arg-max mean [deg]",
        "E_R refined mean",
        "median",
        "p90",
        "< 1 / 2 / 5 deg [%]",
        "E_T arg-max mean [m]",
        "E_T refined mean [m]",
        "E_T / range [%]",
        "ESA score (spec2019)",
        "converged [%] (its E_R mean)",
        "s / image",
    ]
    ks = sorted({s["top_k"] for sets in ref.values() for s in sets.values()})
    k = str(ks[-1]) if len(ks) == 1 else f"{ks[-1]} (or, for a net with fewer attitudes, all {ks[0]})"
    first = next(iter(next(iter(ref.values())).values()))
    limit = first["limit"]
    peers = PEERS
    return [
        "## Refined poses: the top-k labels into a continuous pose (`jaxpose.refine`)\n",
        table(header, rows),
        f"\nEach image's {k} most probable attitudes (probabilities summed over ranges) are refined by fitting the "
        "edges of the model, rendered at each hypothesis, to the image's sub-pixel edges (Levenberg-Marquardt over "
        "SE(3) in JAX); the best render-and-compare score (silhouette IoU x (1 - capped chamfer) x the "
        "correlation of render and image) wins and is the confidence; a best fit scoring under 0.9 is retried "
        "turned by the cube's 23 rotations, and a still weak one by a search over 4800 attitudes' lit silhouettes"
        + ("" if first.get("fallbacks", True) else " (not at this scale: a quick check only)")
        + ". "
        "'Converged' is a score of "
        "at least 0.8 with most edges matched (the share, and the mean E_R on those images). "
        + (
            f"At most {limit} images per set: where 'images' is smaller than the set's test split (imitation-25 "
            "and flight-1k: the whole set), a fixed random subset (seed 0). "
            if limit
            else "Every test image. "
        )
        + (
            "The arg-max columns are the same net's arg-max label on the same images.\n"
            if all("argmax" in s for sets in ref.values() for s in sets.values())
            else "The arg-max columns are the same net's arg-max label on the whole split.\n"
        ),
        "**What E_T measures here.** On clean-648 and clean-3k the test poses lie on the label grid (boresight, "
        "grid ranges), so the arg-max E_T only counts range-class errors; on uncentered-1..3 (clean's attitudes at "
        "3 m, the target moved 0.2 m off the boresight along x, y or both) it is that offset, since a label puts "
        "the target on the boresight. The refined E_T is a continuous "
        "estimate on every set; on imitation-25 and flight-1k (off-grid: continuous ranges, free roll, the "
        "target off the boresight) it is a real translation error for both columns.\n",
        "**Not like-for-like, for context only:** the SPEC2019 winner's ESA score "
        f"{peers['spec2019_winner_score']} is on SPEED's synthetic test set (another target, 1920 x 1200 "
        f"images); SPNv2's {_f(peers['spnv2_prisma25']['E_R_deg'])} deg / {_f(peers['spnv2_prisma25']['E_T_m'])} m "
        "and the paper's SVD and EPnP rows are on real flight images, which imitation-25 and flight-1k only "
        "simulate (renders of the same model with the same renderer, so the refinement's model is exact).\n",
        *(
            ["![net8 + refinement on imitation-25](imitation_refined.png)\n"]
            if "imitation_refined.png" in res["figures"]
            else []
        ),
    ]


def _trunks(res: dict) -> list[str]:
    if not res.get("trunks"):
        return []
    rows = [[k, v["weights"], _pct(v["accuracy"])] for k, v in res["trunks"].items()]
    return [
        "## Trunks compared (net6 protocol, clean-18 test accuracy)\n",
        table(["trunk", "weights", "accuracy [%]"], rows),
        "",
    ]


def _datasets(res: dict) -> list[str]:
    rows = []
    for r, d in res["datasets"].items():
        s = d["splits"]
        rows.append([r, f"{d['scale']:g}", d["images"], f"{s['train']} / {s['val']} / {s['test']}"])
    return ["## Datasets\n", table(["recipe", "scale", "images", "train / val / test"], rows)]


def _settings(res: dict) -> list[str]:
    first = next(iter(res["runs"].values()))["config"]
    rows = [
        [n, r["num_classes"], r["train_images"], r["best_epoch"], _pct(r["best_val_accuracy"])]
        for n, r in res["runs"].items()
    ]
    return [
        "\n## Settings\n",
        "Every net: "
        + ", ".join(f"{k} = {v}" for k, v in first.items() if k not in ("level", "flip"))
        + "; flip augmentation for net1..net5 only. Per-net training images:\n",
        table(["net", "labels", "training images", "best epoch", "best val accuracy [%]"], rows),
    ]


def _times(res: dict) -> list[str]:
    out = [
        "\n## Commands\n\n```sh\n" + "\n".join(res["commands"]) + "\n```\n",
        "## Time per step\n\n" + table(["step", "seconds"], [[k, f"{v:.1f}"] for k, v in res["steps_seconds"].items()]),
    ]
    if res.get("epoch_seconds"):
        rows = [[k, v["epochs"], f"{v['seconds']:.1f}"] for k, v in res["epoch_seconds"].items()]
        out.append(
            "\nEach run's own epochs, from its `metrics.jsonl` (whenever they ran: a run reused from an earlier "
            "`reproduce` costs almost nothing in the table above):\n\n" + table(["run", "epochs", "seconds"], rows)
        )
    out.append("\n## Software\n\n" + ", ".join(f"{k} {v}" for k, v in res["versions"].items() if k != "devices") + "\n")
    return out


def render_report(res: dict) -> str:
    """The Markdown report of a results dictionary (every number comes from it)."""
    sections = [_header, _type1, _net6, _type2, _imitation, _refined]
    lines = [ln for section in sections for ln in section(res)]
    if res.get("skipped"):
        lines.append(f"**Not run in this report:** {', '.join(res['skipped'])}.\n")
    for section in (_trunks, _datasets, _settings, _times):
        lines += section(res)
    return "\n".join(lines) + "\n"
