"""The Markdown report of a reproduction: every number comes from the results dictionary of
:func:`jaxpose.paper.reproduce.reproduce`, one function per section, tables through :func:`table`."""

from __future__ import annotations

import json
import re

import numpy as np

from jaxpose.paper.nets import NETS, PAPER, PEERS, TYPE1_TESTS, WHOLE_SETS
from jaxpose.pipeline import START_WITHIN_DEG
from jaxpose.refine import RefineConfig

__all__ = ["render_report", "summary_lines", "table", "type1_trends"]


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
        "the trunk comparison at the end shows the others that ran." + _centred_note(res) + "\n",
        "**Data:** rendered by jaxpose (procedural Tango, moderngl EGL), not the paper's renderer; "
        "`imitation-25` is a stand-in for the paper's Imitation-25, its renders at PRISMA flight poses (here a "
        "simulated HCW trajectory).\n",
        "**Definitions.** Accuracy: the share of test images whose most probable label is their true label "
        "(Algorithm 1). E_R: the angle of q_true * conj(q_est) in degrees, folded so that q and -q give the same "
        "error (0 to 180 deg); the paper writes 2 acos(z_s) without the absolute value, which runs to 360 deg "
        "(its EPnP maximum of 215.9 deg needs that form). E_T: |t_est - t_true| in metres; what it measures "
        "depends on the test set, and each section says what.\n",
    ]


def _centred_note(res: dict) -> str:
    """The nets trained on the trunk's centred view, and that view's trunk, named (none: empty)."""
    own = {n: r["config"]["trunk"] for n, r in res["runs"].items() if NETS.get(n) and NETS[n].centred}
    if not own:
        return ""
    return (
        f" {', '.join(own)} {'runs' if len(own) == 1 else 'run'} on the same network's centred view "
        f"(`{'`, `'.join(sorted(set(own.values())))}`: each image moved by whole pixels so that its target's "
        "centroid lies on the centre, in training and after), a variant, not the paper's protocol."
    )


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
        "The paper's trends, each checked against the table above:\n",
        *(f"- {'holds' if ok else '**does not hold**'}: {text}" for text, ok in type1_trends(t1)),
        "",
        *_noise_variant(t1, res.get("runs", {})),
    ]


def _noise_variant(t1: dict, runs: dict) -> list[str]:
    """What jaxpose's ``net5-noise`` variant changes, and whether it is the most accurate on each noisy set."""
    if "net5-noise" not in t1:
        return []
    others = [n for n in ("net1", "net2", "net3", "net4", "net5") if n in t1]

    def acc(n, d):
        return 100 * t1[n][d]["accuracy"]

    counts = "; ".join(f"{n} {runs[n]['train_images']} training images" for n in ("net5", "net5-noise") if n in runs)
    lines = []
    for d in ("gaussian-1", "gaussian-5", "gaussian-10"):
        best = max(others, key=lambda n: acc(n, d)) if others else None
        ok = best is None or acc("net5-noise", d) >= acc(best, d)
        lines.append(
            f"- {'holds' if ok else '**does not hold**'}: net5-noise is the most accurate on {d}: "
            f"{acc('net5-noise', d):.1f} %"
            + ("" if best is None else f"; the best of {', '.join(others)}: {best} {acc(best, d):.1f} %")
        )
    return [
        "**jaxpose's variant `net5-noise`** (not the paper's protocol): net5's clean and gaussian-1 training images "
        "plus as many of gaussian-5's and of gaussian-10's train splits as it takes of gaussian-1's (at paper scale "
        f"873 + 3 x 436; here {counts}), so it has seen every test set's noise in training (on other poses than the "
        "test splits'); net5 saw only gaussian-1's. Same trunk, head, epochs and model selection (clean's val split) "
        "as net5:\n",
        *lines,
        "",
    ]


#: How far apart (percentage points) the nets' clean accuracies may be for "about equally accurate" to hold.
EQUAL_WITHIN = 5.0


def type1_trends(t1: dict) -> list[tuple[str, bool]]:
    """The paper's Type 1 findings, each as ``(sentence with the measured numbers, whether it holds)``: only
    those whose nets were all run."""
    nets = [n for n in ("net1", "net2", "net3", "net4", "net5") if n in t1]

    def acc(n, d):
        return 100 * t1[n][d]["accuracy"]

    out = []
    if len(nets) == 5:
        clean = [acc(n, "clean") for n in nets]
        spread = max(clean) - min(clean)
        out.append(
            (
                f"the nets are about equally accurate on clean (within {EQUAL_WITHIN:g} points): they span "
                f"{min(clean):.1f} to {max(clean):.1f} % ({spread:.1f} points)",
                spread <= EQUAL_WITHIN,
            )
        )
    noisy = ("clean", "gaussian-1", "gaussian-5", "gaussian-10")
    falls = [n for n in nets if all(acc(n, a) >= acc(n, b) for a, b in zip(noisy[:-1], noisy[1:], strict=True))]
    if nets:
        rest = [n for n in nets if n not in falls]
        out.append(
            (
                "accuracy falls as noise grows (clean >= gaussian-1 >= gaussian-5 >= gaussian-10) for every net"
                + (f"; not for {', '.join(rest)}" if rest else "")
                + ": "
                + "; ".join(f"{n} " + " / ".join(f"{acc(n, d):.1f}" for d in noisy) for n in nets),
                not rest,
            )
        )
    if len(nets) == 5:
        for d in noisy[1:]:
            best = max(nets, key=lambda n: acc(n, d))
            out.append(
                (
                    f"net5 (trained with some noise) is the most accurate on {d}: net5 {acc('net5', d):.1f} %"
                    + ("" if best == "net5" else f", {best} {acc(best, d):.1f} %"),
                    acc("net5", d) >= acc(best, d),
                )
            )
        for d in ("clean", "uncentered-1", "uncentered-2", "uncentered-3"):
            others = {n: acc(n, d) for n in ("net2", "net3", "net4")}
            out.append(
                (
                    f"net1 (the most clean training images) beats net2, net3 and net4 on {d}: net1 "
                    f"{acc('net1', d):.1f} % against " + ", ".join(f"{n} {v:.1f}" for n, v in others.items()),
                    all(acc("net1", d) > v for v in others.values()),
                )
            )
    return out


def _net6(res: dict) -> list[str]:
    if "net6" not in res["type2"]:
        return []
    a = res["type2"]["net6"]["clean-18"]
    rows = [
        ["accuracy [%]", _pct(a["accuracy"]), _pct(PAPER["net6_accuracy"])],
        ["macro F-measure [%]", _pct(a["macro_f1"]), "-"],
    ]
    shared = a.get("test_attitudes_in_train")
    return [
        "## net6 on clean-18 (18 labels)\n",
        table(["", "jaxpose", "paper"], rows) + "\n",
        *(
            [
                f"{_pct(shared)} % of clean-18's test images have an attitude that is also a training image's, at "
                "another range: the paper's protocol puts the same camera directions on each of the three spheres, "
                "so most test views were seen in training at another distance.\n"
            ]
            if shared is not None
            else []
        ),
        "![t-SNE of net6's penultimate layer by range](net6_tsne.png)\n",
    ]


def _top(r: dict) -> str:
    return next(k for k in r if k.startswith("top"))


#: The Type 2 rows: (net, its test set, the paper's numbers it is set against, how the row reads the paper).
TYPE2_ROWS = (
    ("net7", "clean-648", "net7_clean648", "648 labels"),
    ("net8", "clean-3k", "net8_clean3k", "the 3000-label reading"),
    ("net8-15000", "clean-3k", "net8_clean3k", "the literal 15,000-label reading"),
    ("net7-soft", "clean-648", "net7_clean648", "648 labels, soft pose labels"),
    ("net8-soft", "clean-3k", "net8_clean3k", "the 3000-label reading, soft pose labels"),
    ("net8-factored", "clean-3k", "net8_clean3k", "the 3000-label reading, a factored label layer"),
    ("net8-15000-factored", "clean-3k", "net8_clean3k", "the literal 15,000-label reading, a factored label layer"),
    (
        "net8-15000-factored-centred",
        "clean-3k",
        "net8_clean3k",
        "the literal 15,000-label reading, a factored label layer, the trunk's centred view",
    ),
)


def _grid(res: dict, level: str) -> dict | None:
    return next((g for g in (res.get("grids") or {}).get("rows", []) if g["level"] == level), None)


def _grid_cell(g: dict | None, level: str) -> str:
    if g is None:
        return level
    radii = g["radii_m"]
    return f"{g['labels']} ({radii[0]:g}..{radii[-1]:g} m, n = {g['n']}, m = {g['m']})"


def et_bound(accuracy: float, radii) -> float:
    """The most on-grid E_T can be at ``accuracy``: every wrong image one whole radius span off."""
    return (1 - accuracy) * (max(radii) - min(radii))


def _type2(res: dict) -> list[str]:
    t2, rows = res["type2"], []
    for name, recipe, key, _ in TYPE2_ROWS:
        paper = PAPER[key]
        level = NETS[name].level
        floor = (res.get("floors") or {}).get(recipe, {}).get(level)
        cells = [f"{name} on {recipe}", _grid_cell(_grid(res, level), level), _f(floor)]
        paper_cell = f"{_pct(paper['accuracy'])} / {_f(paper['E_R_deg'])} / {_f(paper['E_T_m'], 2)}"
        if name in t2 and recipe in t2[name]:
            r = t2[name][recipe]
            top = _top(r)
            cells += [
                _pct(r["accuracy"]),
                _f(r["argmax"]["E_R_deg"]["mean"]),
                _f(r[top]["E_R_deg"]["mean"]),
                _f(r["argmax"]["E_T_m"]["mean"], 3),
                _f(r[top]["E_T_m"]["mean"], 3),
            ]
        elif floor is not None:  # its test set was built for another net: the row says it did not run
            cells += ["not run in this report"] + [""] * 4
        else:
            continue
        rows.append(cells + [paper_cell])
    if not rows:
        return []
    header = [
        "net on set",
        "labels (radii, n, m)",
        "arg-max E_R floor [deg]",
        "accuracy [%]",
        "E_R arg-max [deg]",
        "E_R top-5 mean [deg]",
        "E_T arg-max [m]",
        "E_T top-5 mean [m]",
        "paper: acc / E_R / E_T",
    ]
    shown = {r[0].split(" on ")[0] for r in rows}
    notes = [
        "\nArg-max is the paper's estimate (the most probable label's pose); the top-5 mean is jaxpose's "
        "(probability-weighted quaternion mean and expected range of the five most probable labels). The arg-max "
        "E_R floor is the mean angle from the test split's true attitudes to their nearest label attitude: no "
        "arg-max estimate can have a lower mean E_R on this split.\n",
    ]
    if shown & {"net8", "net8-15000"}:
        notes.append(
            "**Two readings of net8.** The paper's table gives its 3000-label level as n = 300 camera locations "
            "with m = 10 rolls on 5 spheres, which is 15,000 labels, not 3000. jaxpose's `3000` preset "
            "(n = 60, m = 10) is a reinterpretation that gives 3000 labels; `net8-15000` trains the row as written. "
            "Accuracy is judged under the grid a row trains on, so the two rows' accuracies are not the same "
            "measure; the paper's 11.94 deg lies "
            + (
                f"below the 3000-label grid's floor ({_f(res['floors']['clean-3k']['3000'])} deg) and above the "
                f"15,000-label one ({_f(res['floors']['clean-3k']['15000'])} deg) on this test split."
                if "clean-3k" in (res.get("floors") or {})
                else "between the two grids' floors."
            )
            + "\n"
        )
    g648 = _grid(res, "648")
    if g648 is not None:
        p = PAPER["net7_clean648"]
        bound = et_bound(p["accuracy"], g648["radii_m"])
        notes.append(
            "**What E_T measures here.** The test images of clean-648 and clean-3k sit exactly on their grid's "
            "ranges and a label's estimate is t = (0, 0, r_label), so E_T is 0 whenever the range class is right: it "
            "counts range-class errors, nothing else. At accuracy a on spheres r_min..r_max it can be at most "
            f"(1 - a)(r_max - r_min): {_f(bound)} m for the paper's net7 (83.3 % on 8..11 m), below the paper's "
            f"{_f(p['E_T_m'])} m, so the paper's E_T cannot be this definition on this kind of test set and the E_T "
            "columns are not compared with it. The refined rows below measure a continuous E_T.\n"
        )
    return ["## Type 2: pose accuracy on the test splits\n", table(header, rows), *notes]


def _error_cells(e_r: dict, e_t: dict) -> list[str]:
    return [_f(e_r[k]) for k in ("mean", "min", "max", "std")] + [_f(e_t[k], 3) for k in ("mean", "min", "max", "std")]


def _imitation(res: dict) -> list[str]:
    t2, rows = res["type2"], []
    for name in (row[0] for row in TYPE2_ROWS):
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
    for method, v in PAPER["flight_table"].items():
        rows.append(
            [f"paper {method} (its Imitation-25, not rerun)", *(_f(x) for x in v["E_R_deg"])]
            + [_f(x) for x in v["E_T_m"]]
            + [f"{v['available']:g}"]
        )
    header = ["method", "E_R mean", "E_R min", "E_R max", "E_R std"]
    header += ["E_T mean", "E_T min", "E_T max", "E_T std", "available [%]"]
    out = [
        "## imitation-25 (jaxpose's stand-in for the paper's Imitation-25): the paper's comparison table\n",
        table(header, rows) + "\n",
        "The paper's rows are its own numbers on its Imitation-25: its own renders of the Tango at 25 poses taken "
        "from PRISMA's flight-dynamics products (not public), not flight images. jaxpose's rows are on its "
        "imitation-25: its renders at 25 poses of a simulated flight-like trajectory. Both are renders at "
        "flight-like poses by the renderer that made each side's training images, so neither measures real "
        "imagery; they are still not the same test set (other poses, model and renderer), so neither side is "
        "better than the other on this table. Availability is the share of images given an answer "
        "(high confidence: the two most probable labels' probability ratio above 2).\n",
    ]
    for kind in ("high", "low"):
        fig = f"imitation_{kind}_confidence.png"
        if fig in res["figures"]:
            out.append(f"![net8 {kind}-confidence solutions]({fig})\n")
        elif "imitation-25" in t2.get("net8", {}):
            out.append(f"net8 gave no {kind}-confidence solution on imitation-25.\n")
    return out


def _starts(summary: dict) -> str:
    """The classifier's share of images with a start in the solver's basin, by its top 5 and its top k."""
    st = summary["starts"]
    return f"{_pct(st['top5'])} / {_pct(st['topk'])}"


def unchecked_note(ref: dict) -> str:
    """The rows with records resumed without a check of their starts (migrated from before records kept them,
    perhaps from another classifier's top-k), named with how many of their images."""
    old = [
        f"{name} on {recipe} ({s['records_unchecked']} of {s['images']})"
        for name, sets in ref.items()
        for recipe, s in sets.items()
        if s["records_unchecked"]
    ]
    if not old:
        return ""
    return (
        "Resumed from records that predate the check of their starts, so they may come from an earlier training "
        "of the net (delete the folder to refine them again): " + ", ".join(old) + ". "
    )


def _view_note(ref: dict) -> str:
    """What the classifier was shown for the starts, set by set: the centred view (and on how many images it moved
    the target), or the images as they are."""
    groups: dict[str, list[str]] = {}
    named = {"as-is": "the images as they are", "shift": "the centred view", "turn": "the turned view"}
    for name, sets in ref.items():
        for recipe, s in sets.items():
            if "view" in s:  # the view the records came from
                kind = named.get(s["view"], "views that differ from record to record")
            elif s.get("centre") is None:
                kind = "the images as they are"
            else:
                kind = "the centred view"
            moved = f" ({s['centred_images']} of {s['images']} moved)" if s.get("centred_images") else ""
            groups.setdefault(kind, []).append(f"{name} on {recipe}{moved}")
    share = next((s["centre"] for sets in ref.values() for s in sets.values() if s.get("centre")), None)
    if share is None or list(groups) == ["the images as they are"]:
        return ""
    turned = (
        " (the turned view: the image resampled as the camera turned onto the target sees it, "
        "`jaxpose.refine.turned_view`)"
        if "the turned view" in groups
        else ""
    )
    return (
        f"The centred view shows the classifier each target lying more than {100 * share:.1f} % of the width off "
        "centre moved onto the centre (`jaxpose.refine.centred`: its training images had the target on the "
        f"boresight){turned}, the others as they are. Starts from "
        + "; from ".join(f"{kind}: {', '.join(names)}" for kind, names in groups.items())
        + ". "
    )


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
                    _starts(s),
                    _f(s["seconds_per_image"]),
                ]
            )
    skipped = res.get("refine_skipped") or []
    note = [f"Not refined in this report: {', '.join(skipped)}.\n"] if skipped else []
    if not rows:
        return ["## Refined poses: the top-k labels into a continuous pose (`jaxpose.refine`)\n", *note] if note else []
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
        f"truth within {START_WITHIN_DEG:g} deg of a top-5 / top-k start [%]",
        "s / image",
    ]
    ks = sorted({s["top_k"] for sets in ref.values() for s in sets.values()})
    k = str(ks[-1]) if len(ks) == 1 else f"{ks[-1]} (or, for a net with fewer attitudes, all {ks[0]})"
    first = next(iter(next(iter(ref.values())).values()))
    limit = first["limit"]
    peers = PEERS
    cfg = RefineConfig()  # the settings every refined folder of the report was made with (the defaults)
    attitudes = cfg.search.directions * cfg.search.rolls
    return [
        "## Refined poses: the top-k labels into a continuous pose (`jaxpose.refine`)\n",
        table(header, rows),
        f"\nEach image's {k} most probable attitudes (probabilities summed over ranges) are refined by fitting the "
        "edges of the model, rendered at each hypothesis, to the image's sub-pixel edges (Levenberg-Marquardt over "
        "SE(3) in JAX); the best render-and-compare score (silhouette IoU x (1 - capped chamfer) x the "
        "correlation of render and image; on a noisy image the render's agreement with the image pixel by pixel, "
        f"as the noisy sensor reads it) wins and is the confidence; a best fit scoring under {cfg.flips.below:g} is "
        f"retried turned by the cube's 23 rotations, and one still under {cfg.search.below:g} by a search over "
        f"{attitudes} attitudes' lit silhouettes"
        + ("" if first.get("fallbacks", True) else " (not at this scale: a quick check only)")
        + "; a noisy image's answer is last aligned to its pixels (Levenberg-Marquardt on the smoothed residual). "
        f"'Converged' is a score of at least {cfg.converged.score:g} with most edges matched (the share, and the "
        "mean E_R on those images). 'Truth within "
        f"{START_WITHIN_DEG:g} deg' is the share of images whose true attitude is within {START_WITHIN_DEG:g} deg of "
        "one of the starts the classifier hands the solver (whose basin is a few tens of degrees): the 5 (or k) most "
        "probable label attitudes, each turned onto the target's line of sight (the ray of its image centroid) as "
        "the solver's starts are. "
        + (
            f"At most {limit} images per set: where 'images' is smaller than the set's test split (imitation-25 "
            "and flight-1k: the whole set), a fixed random subset (seed 0). "
            if limit
            else "Every test image. "
        )
        + _view_note(ref)
        + unchecked_note(ref)
        + (
            "The arg-max columns are the same net's arg-max label on the same images, of the view it was shown.\n"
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
        "are on the 25 real PRISMA flight images; the paper's SVD and EPnP rows are on its Imitation-25 (its renders "
        "at PRISMA flight poses), and imitation-25 and flight-1k are jaxpose's renders of the model the refinement "
        "fits (so its model is exact).\n",
        *(
            ["![net8 + refinement on imitation-25](imitation_refined.png)\n"]
            if "imitation_refined.png" in res["figures"]
            else []
        ),
        *note,
    ]


def _heads(res: dict) -> list[str]:
    """Every net trained with jaxpose's head and with the paper's, on the same features, data and schedule."""
    heads = res.get("heads") or {}
    skipped = (
        [f"Not trained with the paper's head in this report: {', '.join(res['heads_skipped'])}.\n"]
        if res.get("heads_skipped")
        else []
    )
    if not heads:
        return ["## Heads compared: jaxpose's default and the paper's\n", *skipped] if skipped else []

    def pair(v, key, cell):
        mine = (v["jaxpose"] or {}).get(key)
        return f"{cell(mine)} / {cell(v['paper'].get(key))}"

    six = [n for n, h in heads.items() if h["config"]["level"] == "6"]
    rows6 = [[n, *(pair(heads[n]["sets"][d], "accuracy", _pct) for d in TYPE1_TESTS)] for n in six]
    rows = [
        [n, d, pair(v, "accuracy", _pct), pair(v, "E_R_deg", _f)]
        for n, h in heads.items()
        if n not in six
        for d, v in h["sets"].items()
    ]
    first = next(iter(res["runs"].values()))["config"]
    theirs = next(iter(heads.values()))["config"]
    out = [
        "## Heads compared: jaxpose's default and the paper's\n",
        f"jaxpose's head: LayerNorm on the frozen features, then {' x '.join(map(str, first['hidden']))} ReLU "
        f"units with dropout {first['dropout']:g}, then the labels. The paper's head: fc layers of "
        f"{' and '.join(map(str, theirs['hidden']))} ReLU units, each with dropout {theirs['dropout']:g}, then the "
        "labels, no normalisation (`jaxpose train --head paper`). Both train on the same cached trunk features, "
        "images, epochs and optimiser. Each cell is jaxpose's head / the paper's head.\n",
    ]
    if rows6:
        out += ["Accuracy [%], 6 labels:\n", table(["net", *TYPE1_TESTS], rows6), ""]
    if rows:
        out += [table(["net", "test set", "accuracy [%]", "arg-max mean E_R [deg]"], rows), ""]
    return out + skipped


def _discretisation(res: dict) -> list[str]:
    """The label grids with their E_R floors, and the paper's discretisation figures."""
    grids = res.get("grids")
    if not grids:
        return []
    floors = res.get("floors") or {}
    sets = list(floors)
    rows = []
    for g in grids["rows"]:
        radii = ", ".join(f"{r:g}" for r in g["radii_m"])
        rows.append(
            [
                g["level"],
                g["labels"],
                f"{{{radii}}}",
                g["n"],
                g["m"],
                f"{_f(g['floor_uniform_mean_deg'])} / {_f(g['floor_uniform_max_deg'])}",
                _f(g["floor_roll0_mean_deg"]),
                *(_f(floors[d].get(g["level"], float("nan"))) for d in sets),
            ]
        )
    header = ["level", "labels", "radii [m]", "n", "m", "uniform SO(3): mean / max [deg]", "roll 0: mean [deg]"]
    header += [f"on {d}: mean [deg]" for d in sets]
    out = [
        "## Pose-space discretisation\n",
        table(header, rows),
        f"\nEach cell is the angle from attitudes to their nearest label attitude, the E_R floor of an arg-max "
        f"label: over {grids['samples']} uniformly random attitudes, over as many camera directions with zero "
        "roll (what the m = 1 datasets contain), and over each set's test split (flight-like sets: every image). "
        "'3000' is jaxpose's reading of the paper's 3000-label row; '15000' is the row as written.\n",
    ]
    if "discretisation.png" in res["figures"]:
        out.append("![The pose space's discretisation](discretisation.png)\n")
    if "clean648_labels.png" in res["figures"]:
        out.append("![Images of four clean-648 labels](clean648_labels.png)\n")
    return out


def trunks_section(res: dict) -> list[str]:
    if not res.get("trunks"):
        return []
    rows = [[k, v["weights"], _pct(v["accuracy"])] for k, v in res["trunks"].items()]
    out = [
        "## Trunks compared (net6 protocol, clean-18 test accuracy)\n",
        table(["trunk", "weights", "accuracy [%]"], rows),
        "",
    ]
    if "efficientnet-zoom" in res["trunks"]:
        out.append(
            "`efficientnet-zoom` is jaxpose's variant of the EfficientNet trunk, not the paper's protocol: the same "
            "frozen weights read each image twice, as it is and as a square around the target scaled to the whole "
            "frame and brightened (`jaxpose.learn.trunks.zoomed`), and the head gets both sets of features and a "
            "code of the square's size (the range the zoom took away); the rest is net6's protocol (images, head, "
            "epochs, model selection).\n"
        )
    return out


def _datasets(res: dict) -> list[str]:
    rows = []
    for r, d in res["datasets"].items():
        s = d["splits"]
        tested = f"all {d['images']} (the whole set)" if r in WHOLE_SETS else f"test split ({s['test']})"
        rows.append([r, f"{d['scale']:g}", d["images"], f"{s['train']} / {s['val']} / {s['test']}", tested])
    header = ["recipe", "scale", "images", "train / val / test", "evaluated on"]
    return ["## Datasets\n", table(header, rows)]


def _settings(res: dict) -> list[str]:
    """The settings every run shares in one line, and each run's own (those that differ between runs) in its row."""
    configs = {n: r["config"] for n, r in res["runs"].items()}
    first = next(iter(configs.values()))
    keys = [k for k in first if k not in ("level", "flip")]
    shared = [k for k in keys if len({json.dumps(c.get(k)) for c in configs.values()}) == 1]
    own = [k for k in keys if k not in shared]
    rows = [
        [n, r["num_classes"], r["train_images"], r["best_epoch"], _pct(r["best_val_accuracy"])]
        + ([", ".join(f"{k} = {configs[n].get(k)}" for k in own)] if own else [])
        for n, r in res["runs"].items()
    ]
    header = ["net", "labels", "training images", "best epoch", "best val accuracy [%]"]
    return [
        "\n## Settings\n",
        "Every net: "
        + ", ".join(f"{k} = {first[k]}" for k in shared)
        + "; flip augmentation for net1..net5 only. Per-net training images"
        + (" and the settings that differ between nets" if own else "")
        + ":\n",
        table(header + (["its own settings"] if own else []), rows),
    ]


def _times(res: dict) -> list[str]:
    out = [
        "\n## Commands\n\n```sh\n" + "\n".join(res["commands"]) + "\n```\n",
        "## Time per step\n\n"
        "What each step of this invocation took (a step that resumed what an earlier `reproduce` left, a trained run "
        "or a finished refinement, costs little here):\n\n"
        + table(["step", "seconds"], [[k, f"{v:.1f}"] for k, v in res["steps_seconds"].items()]),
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
    sections = [_header, _discretisation, _type1, _net6, _type2, _imitation, _refined, _heads]
    lines = [ln for section in sections for ln in section(res)]
    if res.get("skipped"):
        lines.append(f"**Not run in this report:** {', '.join(res['skipped'])}.\n")
    for section in (trunks_section, _datasets, _settings, _times):
        lines += section(res)
    return "\n".join(lines) + "\n"


def summary_lines(res: dict) -> list[str]:
    """The lines ``jaxpose reproduce`` ends with: net6's accuracy, net7's and net8's against the paper, and each
    refined set's errors, from the results dictionary (``results.json``) ``res``."""
    lines, t2 = [], res["type2"]
    if "net6" in t2:
        acc, paper = 100 * t2["net6"]["clean-18"]["accuracy"], 100 * PAPER["net6_accuracy"]
        lines.append(f"net6 accuracy on clean-18: {acc:.1f} % (paper {paper:.1f} %)")
    # on-grid test sets: E_T only counts range-class errors there, so it is not set against the paper's
    for name, recipe, key in (("net7", "clean-648", "net7_clean648"), ("net8", "clean-3k", "net8_clean3k")):
        paper = f"{100 * PAPER[key]['accuracy']:.1f} % / {PAPER[key]['E_R_deg']:.2f} deg"
        if name in t2:
            r = t2[name][recipe]
            lines.append(
                f"{name} on {recipe}: accuracy {100 * r['accuracy']:.1f} %, E_R {r['argmax']['E_R_deg']['mean']:.2f}"
                f" deg (top-5 mean {r['top5']['E_R_deg']['mean']:.2f} deg), paper {paper}"
            )
    for name, sets in (res.get("refined") or {}).items():
        for recipe, s in sets.items():
            e = s["E_R_deg"]
            lines.append(
                f"{name} refined on {recipe} ({s['images']} images): E_R mean {e['mean']:.2f} / median"
                f" {e['median']:.2f} deg, E_T mean {s['E_T_m']['mean']:.3f} m"
            )
    return lines
