"""The README's Python example runs as written, and the output it shows for the main job is the committed report's."""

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
