"""The README's Python example runs as written, and what the README and docs/classifier.md show of committed
results (the main job's closing lines, the small-scale and paper-scale tables, net6's experiments) is those
results."""

import json
import re
import subprocess
from pathlib import Path

import pytest

from jaxpose.paper.report import summary_lines

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_readme_python_example_runs(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})
    out = capsys.readouterr().out
    assert "mean_deg" in out


def _committed(path: str) -> str:
    """The file at ``path`` as the checkout's commit holds it (skips outside a git checkout)."""
    try:
        out = subprocess.run(["git", "show", f"HEAD:{path}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"git is needed to read the committed {path}: {e}")
    if out.returncode != 0:
        pytest.skip(f"not a git checkout with {path} committed: {out.stderr.strip()}")
    return out.stdout


def test_the_main_jobs_output_in_the_readme_is_the_committed_results():
    """The lines the README shows `make demo` ending with are those `jaxpose reproduce` prints for the committed
    `results/small/results.json`: a report committed with other numbers makes the README's copy stale. The committed
    file, not the working one, which a `make demo` on another host rewrites with that host's numbers."""
    text = README.read_text()
    m = re.search(r"It ends by printing the report's path.*?```text\n(.*?)```", text, flags=re.S)
    assert m, "README has no output block for the main job"
    shown = m.group(1).strip("\n").split("\n")
    res = json.loads(_committed("results/small/results.json"))
    assert shown == summary_lines(res)
    # the lines carry the numbers they claim: net6's accuracy and the last refined set's mean E_R, read directly
    assert f"{100 * res['type2']['net6']['clean-18']['accuracy']:.1f} %" in shown[0]
    net, sets = list(res["refined"].items())[-1]
    recipe, s = list(sets.items())[-1]
    assert shown[-1].startswith(
        f"{net} refined on {recipe} ({s['images']} images): E_R mean {s['E_R_deg']['mean']:.2f}"
    )


def _rows(text: str, header_start: str) -> dict[str, list[str]]:
    """The README table whose header row starts with ``header_start``: its rows by first cell, the other cells."""
    lines = text.split("\n")
    i = next(j for j, line in enumerate(lines) if line.startswith(header_start))
    rows = {}
    for line in lines[i + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def _acc_er(r: dict) -> str:
    """A classifier's accuracy and arg-max mean E_R as the README's tables write them."""
    return f"{100 * r['accuracy']:.1f} % / {r['argmax']['E_R_deg']['mean']:.2f} deg"


def _top5(r: dict) -> str:
    """A classifier's top-5 mean E_R as the README's tables write it."""
    return f"{r['top5']['E_R_deg']['mean']:.2f} deg"


def _refined_cells(s: dict, share_digits: int, esa_digits: int, below=(2,)) -> list[str]:
    """A refined summary's columns that the README's refinement tables share: E_R mean / median / p90, the shares
    below ``below`` deg, E_T (of the range), the ESA score and the converged share (with its E_R); the tables
    differ in the digits of the shares and of the score."""
    e = s["E_R_deg"]
    shares = " / ".join(f"{100 * e[f'below_{d}']:.{share_digits}f}" for d in below)
    return [
        f"{e['mean']:.2f} / {e['median']:.2f} / {e['p90']:.2f}",
        f"{shares} %",
        f"{s['E_T_m']['mean']:.3f} m ({100 * s['E_T_relative']['mean']:.2f} %)",
        f"{s['esa']['spec2019']['score']:.{esa_digits}f}",
        f"{100 * s['converged']:.{share_digits}f} % ({s['converged_only']['E_R_deg']['mean']:.2f} deg)",
    ]


def test_the_small_scale_tables_in_the_readme_are_the_committed_results():
    """The README's small-scale classifier and refinement tables hold the committed report's numbers."""
    res = json.loads(_committed("results/small/results.json"))
    text = README.read_text()
    t2 = res["type2"]
    classifier = _rows(text, "| small scale, same protocol, our renderer |")
    jaxpose = {name.split(" (")[0].split(":")[0]: cells[1] for name, cells in classifier.items()}
    assert jaxpose["net6 on clean-18"] == f"{100 * t2['net6']['clean-18']['accuracy']:.1f} %"
    assert jaxpose["net7 on clean-648"] == _acc_er(t2["net7"]["clean-648"])
    assert jaxpose["net7, top-5 quaternion mean"] == _top5(t2["net7"]["clean-648"])
    assert jaxpose["net8 on clean-3k"] == _acc_er(t2["net8"]["clean-3k"])
    assert jaxpose["net8, top-5 quaternion mean"] == _top5(t2["net8"]["clean-3k"])
    assert jaxpose["net8-factored on clean-3k"] == _acc_er(t2["net8-factored"]["clean-3k"])
    assert jaxpose["net8-factored, top-5 quaternion mean"] == _top5(t2["net8-factored"]["clean-3k"])

    refined = _rows(text, "| net on set (images) | arg-max label: mean E_R / E_T |")
    assert len(refined) == sum(len(sets) for sets in res["refined"].values())
    for net, sets in res["refined"].items():
        for recipe, s in sets.items():
            a = s["argmax"]
            assert refined[f"{net} on {recipe} ({s['images']})"] == [
                f"{a['E_R_deg']['mean']:.2f} deg / {a['E_T_m']['mean']:.3f} m",
                *_refined_cells(s, share_digits=0, esa_digits=3),
            ], (net, recipe)


def test_the_paper_scale_tables_in_the_readme_are_the_committed_report():
    """The rows of the README's paper-scale tables that the committed paper-scale report measured hold its numbers
    (the variants measured outside the report say so in their rows and are not checked here)."""
    res = json.loads(_committed("results/paper/results.json"))
    text = README.read_text()
    t2 = res["type2"]
    nets = _rows(text, "| paper scale, same protocol, our renderer |")
    for net, recipe, start in (
        ("net6", "clean-18", "net6 on clean-18: accuracy"),
        ("net7", "clean-648", "net7 on clean-648: accuracy / mean E_R (grid floor"),
        ("net8", "clean-3k", "net8 on clean-3k, 3000-label reading"),
        ("net8-15000", "clean-3k", "net8-15000 on clean-3k, literal 15,000-label reading"),
        ("net7-soft", "clean-648", "net7-soft on clean-648"),
        ("net8-soft", "clean-3k", "net8-soft on clean-3k"),
    ):
        (cells,) = [c for name, c in nets.items() if name.startswith(start)]
        r = t2[net][recipe]
        if net == "net6":
            assert cells[0] == f"{100 * r['accuracy']:.1f} %"
        else:
            assert cells[:2] == [_acc_er(r), _top5(r)], net
    refined = _rows(text, "| net8 (paper scale), refined, on set |")
    for name, cells in refined.items():
        s = res["refined"]["net8"][name.split(",")[0]]
        assert cells == [
            f"{s['argmax']['E_R_deg']['mean']:.2f} deg",
            *_refined_cells(s, share_digits=1, esa_digits=3),
        ], name
    assert len(refined) == len(res["refined"]["net8"])


def test_the_better_starts_table_in_the_readme_is_the_committed_records():
    """Each row of the README's like-for-like table of refined starts holds its committed folder's summary, and its
    last column counts its records' sources (the first folder named ``<net>-<set>`` under results/factored,
    results/flight, results/paper: net8's retrained run is in results/factored)."""
    text = README.read_text()
    rows = _rows(text, "| paper scale, top-10 refined, same images, same code |")
    assert len(rows) == 9
    for name, cells in rows.items():
        net, recipe = name.split(" (")[0].split(" on ")
        folder = next(
            f"results/{kind}/refine/{net}-{recipe}"
            for kind in ("factored", "flight", "paper")
            if (ROOT / "results" / kind / "refine" / f"{net}-{recipe}").is_dir()
        )
        s = json.loads(_committed(f"{folder}/summary.json"))
        starts = s["starts"]
        expected = [
            f"{100 * starts['top5']:.1f} / {100 * starts['topk']:.1f} %",
            f"{s['argmax']['E_R_deg']['mean']:.2f} deg",
            *_refined_cells(s, share_digits=1, esa_digits=4, below=(2, 5)),
        ]
        records = [json.loads(line) for line in _committed(f"{folder}/records.jsonl").splitlines() if line]
        assert len(records) == s["images"]
        if cells[-1]:  # the sources column (left empty for imitation-25's 25 images)
            sources = [sum(r["source"] == k for r in records) for k in ("starts", "flips", "search")]
            expected.append(" / ".join(map(str, sources)))
        else:
            expected.append("")
        assert cells == expected, folder


DOCS = ROOT / "docs"


def test_the_net6_tables_in_the_docs_are_the_committed_runs():
    """docs/classifier.md's tables of more renders and of boresight rolls hold the committed experiments' JSON
    (results/learning-curve/, results/roll-augment/): each run's test accuracy and errors, the nearest-pose
    medians, and the means of three seeds from their pooled answers."""
    text = (DOCS / "classifier.md").read_text()

    def acc(r):
        return f"{100 * r['test_accuracy']:.1f} %"

    curve = {
        (r["trunk"], r["train_images"]): r
        for r in json.loads(_committed("results/learning-curve/learning_curve.json"))["rows"]
    }
    rows = _rows(text, "| training images | test pose to the nearest training pose, median |")
    assert len(rows) == len(curve) // 2
    for first, cells in rows.items():
        n = int(first.replace(",", ""))
        plain, zoom = curve["efficientnet", n], curve["efficientnet-zoom", n]
        assert (
            cells[0]
            == f"{plain['nearest_training_deg_median']:.2f} deg"
            == f"{zoom['nearest_training_deg_median']:.2f} deg"
        )
        errors = f"{plain['test_errors']} errors" if n == 2619 else str(plain["test_errors"])  # the first row says
        assert cells[1] == f"{acc(plain)} ({errors})", n
        assert cells[2].strip("*").replace("** (", " (") == f"{acc(zoom)} ({zoom['test_errors']})", n

    seeds = [
        {(r["trunk"], r["copies"]): r for r in json.loads(_committed(f"results/roll-augment/{name}.json"))["rows"]}
        for name in ("roll_augment", "roll_augment-seed1", "roll_augment-seed2")
    ]
    rows = _rows(text, "| rolled copies per image | training images |")
    assert len(rows) == 3
    for first, cells in rows.items():
        copies = int(first.split()[0])
        for trunk, at in (("efficientnet", 1), ("efficientnet-zoom", 3)):
            runs = [s[trunk, copies] for s in seeds]
            count = runs[0]["train_images"]
            assert cells[0] == (f"{count:,}" if count >= 10_000 else str(count)), first
            accs = " / ".join(f"{100 * r['test_accuracy']:.1f}" for r in runs)
            errors = " / ".join(str(r["test_errors"]) for r in runs)
            assert cells[at].replace("**", "").startswith(f"{accs} % ("), (first, trunk)
            assert errors in cells[at], (first, trunk)
            pooled = 1 - sum(r["test_errors"] for r in runs) / sum(r["test_images"] for r in runs)
            assert cells[at + 1].strip("*") == f"{100 * pooled:.1f} %", (first, trunk)
