"""reproduce --scale tiny end to end: every table and figure of the report exists and shows the JSON's numbers."""

import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from jaxpose.cli import main
from jaxpose.paper.nets import NETS, REFINED, SCALES, TYPE1_TESTS
from jaxpose.paper.reproduce import reproduce


def _table(report: str, header_start: str, after: str = "") -> list[list[str]]:
    """Rows (cells) of the first Markdown table whose header line starts with ``header_start`` (after the first
    line that starts with ``after``)."""
    lines = report.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith(after))
    start = next(i for i, ln in enumerate(lines) if i >= first and ln.startswith(header_start))
    rows = []
    for ln in lines[start + 2 :]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    return rows


#: How far a cell printed to one decimal may be from its number: half its last digit, and float error on top
#: (an accuracy of 11.75 % is 11.7500...01 in binary, so it prints as 11.8).
HALF_TENTH = 0.05 + 1e-9


def _num(cell: str) -> float:
    return float("nan") if cell == "-" else float(cell)


def _experiment(name: str):
    """The script ``experiments/<name>.py`` as a module (they are scripts, not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parent.parent / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _scipy_deg(q, q_true) -> float:
    """The angle (deg) between wxyz attitudes ``q`` and ``q_true`` by scipy's Rotation (xyzw); an answer with a
    NaN is 180 deg off, as the refined summary scores it."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, np.float64)
    if not np.all(np.isfinite(q)):
        return 180.0
    turn = Rotation.from_quat(np.roll(q, -1)) * Rotation.from_quat(np.roll(np.asarray(q_true), -1)).inv()
    return float(np.degrees(turn.magnitude()))


def _refined_folders(out) -> list[Path]:
    """The refined folders (those with a summary) of the reproduction in ``out``."""
    return sorted(p for p in (out / "refine").iterdir() if (p / "summary.json").exists())


def _scipy_answers(folder) -> tuple[dict, list[dict], np.ndarray]:
    """A refined folder's summary, its records, and each record's E_R (deg) by :func:`_scipy_deg` against the true
    pose that its dataset holds."""
    from jaxpose.datasets import store

    s = json.loads((folder / "summary.json").read_text())
    q_true = store.Dataset(s["dataset"]).poses["q"]
    recs = [json.loads(line) for line in (folder / "records.jsonl").read_text().splitlines()]
    return s, recs, np.array([_scipy_deg(r["q"], q_true[r["id"]]) for r in recs])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "tiny"
    reproduce("tiny", out, progress=False)
    return out


def test_report_files_exist(tiny):
    res = json.loads((tiny / "results.json").read_text())
    for name in ("report.md", "results.json", "type1_accuracy.png", "net6_tsne.png"):
        assert (tiny / name).stat().st_size > 0, name
    report = (tiny / "report.md").read_text()
    for fig in res["figures"]:
        assert (tiny / fig).exists() and f"]({fig})" in report
    assert set(res["runs"]) == set(NETS)
    for name in NETS:
        assert (tiny / "runs" / name / "summary.json").exists()
    assert "jaxpose reproduce --scale tiny" in report and "Time per step" in report
    rows = {r[0]: r for r in _table(report, "| run | epochs | seconds |")}
    for name in NETS:  # each run's own training time, read from its metrics file
        epochs = (tiny / "runs" / name / "metrics.jsonl").read_text().splitlines()
        assert res["epoch_seconds"][name]["epochs"] == len(epochs) == int(rows[name][1])
        assert float(rows[name][2]) == pytest.approx(sum(json.loads(e)["seconds"] for e in epochs), abs=HALF_TENTH)
    assert "stand-in" in report and "not available on this machine" in report


def test_report_numbers_are_the_json_numbers(tiny):
    res = json.loads((tiny / "results.json").read_text())
    report = (tiny / "report.md").read_text()
    rows = _table(report, "| net | clean |")  # Type 1 accuracy
    assert [r[0] for r in rows] == [*(f"net{k}" for k in range(1, 6)), "net5-noise"]
    assert res["runs"]["net5-noise"]["train_images"] > res["runs"]["net5"]["train_images"]  # the noisy sets too
    variant = report.split("**jaxpose's variant `net5-noise`**")[1].split("\n## ")[0]
    for d in ("gaussian-1", "gaussian-5", "gaussian-10"):
        assert (
            f"net5-noise is the most accurate on {d}: {100 * res['type1']['net5-noise'][d]['accuracy']:.1f} %"
            in variant
        )
    for r in rows:
        for cell, recipe in zip(r[1:], TYPE1_TESTS, strict=True):
            assert _num(cell) == pytest.approx(100 * res["type1"][r[0]][recipe]["accuracy"], abs=HALF_TENTH)
    net6 = _table(report, "| | jaxpose | paper |")
    assert _num(net6[0][1]) == pytest.approx(100 * res["type2"]["net6"]["clean-18"]["accuracy"], abs=HALF_TENTH)
    assert net6[0][2] == "99.4"
    type2 = _table(report, "| net on set |")
    assert [r[0] for r in type2] == [
        f"{n} on {s}"
        for n, s in (
            ("net7", "clean-648"),
            ("net8", "clean-3k"),
            ("net8-15000", "clean-3k"),
            ("net7-soft", "clean-648"),
            ("net8-soft", "clean-3k"),
            ("net8-factored", "clean-3k"),
            ("net8-15000-factored", "clean-3k"),
            ("net8-15000-factored-centred", "clean-3k"),
        )
    ]
    for r in type2:
        name, recipe = r[0].split(" on ")
        j = res["type2"][name][recipe]
        assert res["runs"][name]["config"]["soft_deg"] == NETS[name].soft_deg  # each variant trained as it says
        assert res["runs"][name]["config"]["factored"] is NETS[name].factored
        assert res["runs"][name]["config"]["trunk"] == ("pixels-centred" if NETS[name].centred else "pixels")
        assert _num(r[3]) == pytest.approx(100 * j["accuracy"], abs=HALF_TENTH)
        assert _num(r[4]) == pytest.approx(j["argmax"]["E_R_deg"]["mean"], abs=0.005)
        assert _num(r[5]) == pytest.approx(j["top5"]["E_R_deg"]["mean"], abs=0.005)
        assert _num(r[6]) == pytest.approx(j["argmax"]["E_T_m"]["mean"], abs=0.0005)
    imitation = {r[0]: r for r in _table(report, "| method |")}
    j = res["type2"]["net8"]["imitation-25"]
    assert _num(imitation["net8 argmax"][1]) == pytest.approx(j["argmax"]["E_R_deg"]["mean"], abs=0.005)
    assert _num(imitation["net8 argmax"][4]) == pytest.approx(j["argmax"]["E_R_deg"]["std"], abs=0.005)
    hc = imitation["net8 argmax, high confidence"]
    assert _num(hc[-1]) == pytest.approx(100 * j["confidence"]["high_fraction"], abs=HALF_TENTH)
    assert imitation["paper net8 (its Imitation-25, not rerun)"][1] == "30.75"
    assert np.isfinite(res["steps_seconds"]["datasets"])


def test_the_settings_say_what_each_net_was_trained_with(tiny):
    """The settings line names only what every run shares; a setting that differs between runs (factored,
    soft_deg) is in each run's own row, as that run's run.json has it."""
    res = json.loads((tiny / "results.json").read_text())
    report = (tiny / "report.md").read_text()
    every = next(ln for ln in report.splitlines() if ln.startswith("Every net: "))
    assert "factored" not in every and "soft_deg" not in every and "epochs = 3" in every
    rows = {r[0]: r for r in _table(report, "| net | labels | training images |")}
    assert set(rows) == set(res["runs"])
    for name, row in rows.items():
        config = json.loads((tiny / "runs" / name / "run.json").read_text())["config"]
        assert f"factored = {config['factored']}" in row[-1] and f"soft_deg = {config['soft_deg']}" in row[-1]
    assert "factored = True" in rows["net8-factored"][-1] and "factored = False" in rows["net8"][-1]


def test_each_train_command_of_the_report_finds_its_own_run(tiny, capsys):
    """Rerun through the CLI, every ``jaxpose train`` line of the report names the same config and data as the run
    in its --out folder (train refuses a folder holding another run), so it resumes there: no epoch is left."""
    from jaxpose._files import cache_root
    from jaxpose.paper.reproduce import CACHE

    res = json.loads((tiny / "results.json").read_text())
    lines = [c for c in res["commands"] if c.startswith("jaxpose train ")]
    runs = [*NETS, *(f"{n}-paperhead" for n in NETS if n not in SCALES["tiny"].paper_head_skip)]
    assert sorted(ln.rsplit("--out ", 1)[1] for ln in lines) == sorted(str(tiny / "runs" / n) for n in runs)
    for ln in lines:
        assert str(cache_root()) not in ln and CACHE in ln  # reruns on any machine
        assert main(shlex.split(ln.replace(CACHE, str(cache_root())))[1:]) == 0, ln
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        name = Path(ln.rsplit("--out ", 1)[1]).name
        best = res["heads"][name[: -len("-paperhead")]] if name.endswith("-paperhead") else res["runs"][name]
        assert summary["best_val_accuracy"] == pytest.approx(best["best_val_accuracy"])


def test_the_refined_table_shows_the_json_numbers(tiny):
    res = json.loads((tiny / "results.json").read_text())
    report = (tiny / "report.md").read_text()
    rows = _table(report, "| net, top-k refined, on set |")
    assert [r[0] for r in rows] == [f"{n} on {s}" for n, sets in REFINED.items() for s in sets]
    for r in rows:
        name, recipe = r[0].split(" on ")
        j = res["refined"][name][recipe]
        assert int(r[1]) == j["images"] == 2  # the tiny scale's fixed subset
        assert _num(r[2]) == pytest.approx(j["argmax"]["E_R_deg"]["mean"], abs=0.005)  # on the same images
        assert _num(r[7]) == pytest.approx(j["argmax"]["E_T_m"]["mean"], abs=0.0005)
        assert _num(r[3]) == pytest.approx(j["E_R_deg"]["mean"], abs=0.005)
        assert _num(r[4]) == pytest.approx(j["E_R_deg"]["median"], abs=0.005)
        assert _num(r[8]) == pytest.approx(j["E_T_m"]["mean"], abs=0.0005)
        assert _num(r[10]) == pytest.approx(j["esa"]["spec2019"]["score"], abs=5e-5)
        top5, topk = (float(x) for x in r[12].split(" / "))
        assert (top5, topk) == pytest.approx((100 * j["starts"]["top5"], 100 * j["starts"]["topk"]), abs=HALF_TENTH)
    assert "What E_T measures here" in report and "Not like-for-like" in report
    assert "imitation_refined.png" in res["figures"] and (tiny / "imitation_refined.png").stat().st_size > 0


def test_the_refined_records_say_how_the_classifier_saw_each_image(tiny):
    """By default the classifier is shown each target that lies more than CENTRE_BEYOND off centre moved onto the
    centre: every record carries that shift, recomputed here from the dataset's image, and the summary counts them.
    The sets of PLAIN_VIEW are shown as they are: their records say so (no shift) and their command says
    --no-centre."""
    from jaxpose.datasets import store
    from jaxpose.paper.nets import PLAIN_VIEW
    from jaxpose.refine import CENTRE_BEYOND, centred

    res = json.loads((tiny / "results.json").read_text())
    moved = 0
    for name, sets in REFINED.items():
        for recipe in sets:
            s = res["refined"][name][recipe]
            ds = store.Dataset(s["dataset"])
            records = [json.loads(x) for x in Path(s["records"]).read_text().splitlines()]
            command = next(c for c in res["commands"] if c.endswith(f"--out {tiny / 'refine' / f'{name}-{recipe}'}"))
            if (name, recipe) in PLAIN_VIEW:
                assert s["centre"] is None and s["centred_images"] == 0 and "--no-centre" in command
                assert all("view_shift" in rec and rec["view_shift"] is None for rec in records)
            else:
                assert s["centre"] == CENTRE_BEYOND and "--no-centre" not in command
                for rec in records:
                    assert tuple(rec["view_shift"]) == centred(ds.images([rec["id"]])[0])[1]
                assert s["centred_images"] == sum(any(r["view_shift"]) for r in records)
            # no fallbacks at the tiny scale: every image under "none", its mean time the records'
            assert list(s["by_fallbacks"]) == ["none"] and s["by_fallbacks"]["none"]["images"] == len(records)
            seconds = np.mean([r["seconds"] for r in records])
            assert s["by_fallbacks"]["none"]["seconds_mean"] == pytest.approx(seconds)
            assert s["by_fallbacks"]["none"]["E_R_mean"] == pytest.approx(s["E_R_deg"]["mean"], rel=1e-6)
            moved += s["centred_images"]
    assert moved > 0  # the flight-like sets' targets lie off centre


def test_a_refined_summary_scores_the_labels_of_the_refined_poses(tiny):
    """Each refined summary's label accuracy: the label of every refined pose, found here by brute force (the
    nearest grid range, then scipy's angle to each label attitude of it), against the dataset's label."""
    from scipy.spatial.transform import Rotation

    from jaxpose.datasets import store
    from jaxpose.pipeline import refined_labels
    from jaxpose.pose.posegrid import PoseGrid

    def right(rec, ds, level, grid) -> bool:
        q, r = np.asarray(rec["q"], float), np.linalg.norm(rec["t"])
        if not np.all(np.isfinite(q)):
            return False
        near = np.abs(grid.radius - r)
        cand = np.flatnonzero(near <= near.min() + 1e-9)
        angle = Rotation.from_quat(grid.q[cand][:, [1, 2, 3, 0]]).inv() * Rotation.from_quat(q[[1, 2, 3, 0]])
        return bool(cand[np.argmin(angle.magnitude())] == ds.labels(level)[rec["id"]])

    res = json.loads((tiny / "results.json").read_text())
    checked = 0
    for name, sets in REFINED.items():
        level = NETS[name].level
        grid = PoseGrid.preset(level).labels()
        for recipe in sets:
            s = res["refined"][name][recipe]
            ds = store.Dataset(s["dataset"])
            records = [json.loads(x) for x in Path(s["records"]).read_text().splitlines()]
            lab = s["labels"]
            assert lab["level"] == level and lab["images"] == len(records) == s["images"]
            n_right = sum(right(rec, ds, level, grid) for rec in records)
            assert lab["refined_errors"] == len(records) - n_right
            assert lab["refined_accuracy"] == pytest.approx(n_right / len(records))
            assert lab["argmax_accuracy"] == pytest.approx(1 - lab["argmax_errors"] / len(records))
            checked += 1
            # an image without an answer (a NaN pose) is an error, and each arg-max is matched to its image by id
            ids = np.array([r["id"] for r in records])
            truth = ds.labels(level)[ids]
            lost = [dict(r, q=[float("nan")] * 4, t=[float("nan")] * 3) if k == 0 else r for k, r in enumerate(records)]
            again = refined_labels(lost[::-1], ds, level, ids, truth)
            assert again["refined_errors"] == lab["refined_errors"] + int(right(records[0], ds, level, grid))
            assert again["argmax_errors"] == 0 and again["images"] == len(records)
    assert checked == sum(len(s) for s in REFINED.values())


def test_a_summary_measures_the_starts_of_the_view_its_records_came_from(tiny, tmp_path, capsys):
    """Resumed under the other view setting, a folder's arg-max and start coverage stay those of the view its
    records were refined from: centred records rerun with --no-centre keep the centred numbers, and records
    without a view (format 1, written before it existed) are refused until migrated, then rerun centred get the
    plain view's numbers."""
    import shutil

    from jaxpose._files import cache_root
    from jaxpose.paper.reproduce import CACHE

    res = json.loads((tiny / "results.json").read_text())
    ln = next(c for c in res["commands"] if c.startswith("jaxpose refine ") and "net8" in c and "flight-1k" in c)
    base = shlex.split(ln.replace(CACHE, str(cache_root())))[1:]
    folder = Path(ln.rsplit("--out ", 1)[1])
    centred_summary = json.loads((folder / "summary.json").read_text())
    assert centred_summary["centred_images"] > 0  # the views differ on this set

    def run(dst, *extra):
        args = [a for a in base[: base.index("--out")]] + ["--out", str(dst), *extra]
        assert main(args) == 0
        return json.loads((dst / "summary.json").read_text())

    shutil.copytree(folder, tmp_path / "a")
    again = run(tmp_path / "a", "--no-centre")
    assert again["starts"] == centred_summary["starts"] and again["argmax"] == centred_summary["argmax"]
    plain = run(tmp_path / "plain", "--no-centre")  # refined afresh from the images as they are
    shutil.copytree(folder, tmp_path / "b")
    lines = (tmp_path / "b" / "records.jsonl").read_text().splitlines()
    # records as they were written before the view keys (and so before the starts' keys, which came later), with
    # no format: refused, naming the migration; migrated, they are the images as they are
    older_keys = ("view", "view_shift", "view_turn", "view_zoom", "start_attitudes", "start_ranges")
    older_keys += ("format", "unrecorded")
    old = [{k: v for k, v in json.loads(x).items() if k not in older_keys} for x in lines]
    (tmp_path / "b" / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in old))
    capsys.readouterr()
    assert main([a for a in base[: base.index("--out")]] + ["--out", str(tmp_path / "b")]) == 2
    assert "a record of format 1, not 2; `jaxpose migrate-records" in capsys.readouterr().err
    assert main(["migrate-records", str(tmp_path / "b")]) == 0
    older = run(tmp_path / "b")
    migrated = [json.loads(x) for x in (tmp_path / "b" / "records.jsonl").read_text().splitlines()]
    assert all(r["view"] == "as-is" and r["unrecorded"] == ["start_attitudes", "start_ranges"] for r in migrated)
    assert older["centred_images"] == 0 and older["view"] == "as-is" and older["records_unchecked"] == len(old)
    assert older["starts"] == plain["starts"] and older["argmax"] == plain["argmax"]
    assert plain["starts"] != centred_summary["starts"] or plain["argmax"] != centred_summary["argmax"]
    # the starts are measured turned onto each target's line of sight: records without their centroid (written
    # before records held it) get it from the image, the same centroid
    assert all(r["centroid"] is None or len(r["centroid"]) == 2 for r in map(json.loads, lines))
    shutil.copytree(folder, tmp_path / "c")
    dropped = ("centroid", "format", "unrecorded")
    (tmp_path / "c" / "records.jsonl").write_text(
        "".join(json.dumps({k: v for k, v in json.loads(x).items() if k not in dropped}) + "\n" for x in lines)
    )
    assert main(["migrate-records", str(tmp_path / "c")]) == 0
    assert run(tmp_path / "c")["starts"] == centred_summary["starts"]
    assert set(centred_summary["starts"]["label_attitudes"]) == set(centred_summary["starts"]) - {"label_attitudes"}
    # the turned view: its records say so (each moved target's turn, a unit quaternion), and a folder of them
    # resumed with the default shift keeps the turned view's numbers
    turned = run(tmp_path / "turn", "--view", "turn")
    assert turned["view"] == "turn" and centred_summary["view"] == "shift" and plain["view"] == "as-is"
    recs = [json.loads(x) for x in (tmp_path / "turn" / "records.jsonl").read_text().splitlines()]
    assert all(r["view"] == "turn" and r["view_shift"] is None for r in recs)
    assert all(r["view_turn"] is None or abs(np.linalg.norm(r["view_turn"]) - 1) < 1e-9 for r in recs)
    assert turned["centred_images"] == sum(1 for r in recs if r["view_turn"] and r["view_turn"][0] != 1.0) > 0
    again = run(tmp_path / "turn")
    assert again["starts"] == turned["starts"] and again["argmax"] == turned["argmax"] and again["view"] == "turn"
    # the shifted view zoomed to the grid's ranges: each record's zoom is its estimated range over the nearest grid
    # range, which the truth bears out where the target lies well outside them (on 24 images, so that some do);
    # resumed, the numbers stay
    ranged = run(tmp_path / "range", "--view", "shift+range", "--limit", "24")
    assert ranged["view"] == "shift+range" and ranged["range_constant"] > 0
    assert centred_summary["range_constant"] is None and centred_summary["zoomed_images"] == 0
    from jaxpose.datasets import store

    recs = [json.loads(x) for x in (tmp_path / "range" / "records.jsonl").read_text().splitlines()]
    ds = store.Dataset(ranged["dataset"])
    true_range = {i: float(np.linalg.norm(ds.poses["t"][i])) for i in (r["id"] for r in recs)}
    assert all(isinstance(r["view_shift"], list) and r["view_turn"] is None for r in recs)
    far = [r for r in recs if not 7.0 < true_range[r["id"]] < 13.0]
    zoomed = [r for r in far if r["view_zoom"] != 1.0]
    assert far and len(zoomed) >= 0.7 * len(far), (len(zoomed), len(far))
    ratio = [r["view_zoom"] / (true_range[r["id"]] / min(max(true_range[r["id"]], 8.0), 12.0)) for r in zoomed]
    assert np.all(np.abs(np.array(ratio) - 1) < 0.3) and abs(np.median(ratio) - 1) < 0.1, ratio
    assert ranged["centred_images"] == sum(1 for r in recs if any(r["view_shift"]) or r["view_zoom"] != 1.0)
    again = run(tmp_path / "range", "--limit", "24")
    assert ranged["zoomed_images"] == sum(1 for r in recs if r["view_zoom"] != 1.0) >= len(zoomed)
    assert again["starts"] == ranged["starts"] and again["argmax"] == ranged["argmax"]
    assert again["view"] == "shift+range"


def test_each_refine_command_of_the_report_resumes_its_records(tiny, capsys, tmp_path):
    """The report's ``jaxpose refine ...`` lines rerun on this machine (the cache written as a shell
    variable) and find every image done; an interrupted file (a torn last line, a lost record) is finished by
    refining only what is missing, to the same answer; a record from other starts is refined again, and kept."""
    from jaxpose._files import cache_root
    from jaxpose.paper.reproduce import CACHE

    res = json.loads((tiny / "results.json").read_text())
    lines = [c for c in res["commands"] if c.startswith("jaxpose refine ")]
    assert len(lines) == sum(len(s) for s in REFINED.values()) and all(CACHE in ln for ln in lines)
    ln = lines[-1]
    args = shlex.split(ln.replace(CACHE, str(cache_root())))[1:]
    folder = Path(ln.rsplit("--out ", 1)[1])
    before = (folder / "records.jsonl").read_text().splitlines()
    assert main(args) == 0
    assert (folder / "records.jsonl").read_text().splitlines() == before  # nothing redone
    assert "E_R mean" in capsys.readouterr().out
    (folder / "records.jsonl").write_text("\n".join(before[:-1]) + '\n{"id": 12, "q": [1, 0')
    assert main(args) == 0
    after = {json.loads(x)["id"]: json.loads(x) for x in (folder / "records.jsonl").read_text().splitlines()}
    was = {json.loads(x)["id"]: json.loads(x) for x in before}
    assert set(after) == set(was)
    for i, rec in was.items():
        np.testing.assert_allclose(after[i]["q"], rec["q"], atol=1e-6)
        np.testing.assert_allclose(after[i]["t"], rec["t"], atol=1e-6)
    # a record refined from other starts than the run gives its image (here: its starts' order changed) is set
    # aside, not lost, and refined again, to the same answer; a record without its starts (migrated from before
    # records kept them) is resumed, and counted as unchecked (in a copy of the folder, which other tests read)
    import shutil

    from jaxpose.pipeline import upgrade

    capsys.readouterr()
    shutil.copytree(folder, tmp_path / "copy")
    folder = tmp_path / "copy"
    args = args[: args.index("--out")] + ["--out", str(folder)]
    recs = [after[i] for i in sorted(after)]
    assert all(r["start_attitudes"] and len(r["start_attitudes"]) == len(r["start_ranges"]) for r in recs)
    moved, old = dict(recs[0], start_attitudes=recs[0]["start_attitudes"][::-1]), recs[1]
    assert moved["start_attitudes"] != recs[0]["start_attitudes"]  # more than one start, so the order counts
    unchecked = upgrade({k: v for k, v in old.items() if k not in ("start_attitudes", "start_ranges", "format")})
    assert unchecked["start_attitudes"] is None and unchecked["unrecorded"] == ["start_attitudes", "start_ranges"]
    (folder / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [moved, unchecked, *recs[2:]]))
    assert main(args) == 0
    said = capsys.readouterr()
    assert "refined from other starts" in said.err
    assert "records: 1 refined again" in said.out and "1 resumed unchecked" in said.out
    again = {json.loads(x)["id"]: json.loads(x) for x in (folder / "records.jsonl").read_text().splitlines()}
    assert set(again) == set(was) and again[old["id"]] == unchecked
    assert again[moved["id"]]["start_attitudes"] == recs[0]["start_attitudes"]
    np.testing.assert_allclose(again[moved["id"]]["q"], recs[0]["q"], atol=1e-6)
    np.testing.assert_allclose(again[moved["id"]]["t"], recs[0]["t"], atol=1e-6)
    set_aside = [json.loads(x) for x in (folder / "records.replaced.jsonl").read_text().splitlines()]
    assert [{k: v for k, v in r.items() if k != "replaced_at"} for r in set_aside] == [moved]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["records_replaced"] == 1 and summary["records_unchecked"] == 1


def test_the_type1_comment_is_the_numbers(tiny):
    """Each of the paper's Type 1 trends is said to hold exactly when the JSON's accuracies say so."""
    res = json.loads((tiny / "results.json").read_text())
    report = (tiny / "report.md").read_text()
    acc = {n: {d: res["type1"][n][d]["accuracy"] for d in TYPE1_TESTS} for n in res["type1"]}
    said = {}
    for ln in report.splitlines():
        if ln.startswith("- holds: ") or ln.startswith("- **does not hold**: "):
            verdict, text = ln[2:].split(": ", 1)
            said[text.split(":")[0]] = verdict == "holds"
    nets = ["net1", "net2", "net3", "net4", "net5"]
    clean = [acc[n]["clean"] for n in nets]
    assert said["the nets are about equally accurate on clean (within 5 points)"] == (
        100 * (max(clean) - min(clean)) <= 5
    )
    noise = ("clean", "gaussian-1", "gaussian-5", "gaussian-10")
    falls = all(all(acc[n][a] >= acc[n][b] for a, b in zip(noise, noise[1:])) for n in nets)
    key = next(k for k in said if k.startswith("accuracy falls as noise grows"))
    assert said[key] == falls
    for d in noise[1:]:
        assert said[f"net5 (trained with some noise) is the most accurate on {d}"] == (
            acc["net5"][d] >= max(acc[n][d] for n in nets)
        )
    for d in ("clean", "uncentered-1", "uncentered-2", "uncentered-3"):
        assert said[f"net1 (the most clean training images) beats net2, net3 and net4 on {d}"] == all(
            acc["net1"][d] > acc[n][d] for n in ("net2", "net3", "net4")
        )


def test_the_floors_and_shared_attitudes_are_recomputed_by_brute_force(tiny):
    """The report's arg-max floors equal a brute-force nearest label (every label attitude, NumPy), and the share of
    clean-18 test attitudes seen in training equals a direct comparison of the quaternions."""
    from jaxpose.datasets import store
    from jaxpose.pose.posegrid import PoseGrid

    res = json.loads((tiny / "results.json").read_text())
    report = (tiny / "report.md").read_text()
    for recipe, level in (("clean-648", "648"), ("clean-3k", "3000"), ("clean-3k", "15000")):
        ds = store.Dataset(res["datasets"][recipe]["path"])
        q = ds.poses["q"][ds.split_ids("test")].astype(np.float64)
        labels = np.asarray(PoseGrid.preset(level).attitudes(), np.float64)
        dots = np.abs(q @ labels.T).max(axis=1)
        floor = np.degrees(2 * np.arccos(np.clip(dots, 0, 1))).mean()
        assert res["floors"][recipe][level] == pytest.approx(floor, abs=1e-3)
    rows = {r[0]: r for r in _table(report, "| net on set |")}
    assert _num(rows["net8 on clean-3k"][2]) == pytest.approx(res["floors"]["clean-3k"]["3000"], abs=0.005)
    assert _num(rows["net8-15000 on clean-3k"][2]) == pytest.approx(res["floors"]["clean-3k"]["15000"], abs=0.005)
    assert _num(rows["net8-soft on clean-3k"][2]) == pytest.approx(res["floors"]["clean-3k"]["3000"], abs=0.005)
    f15000 = rows["net8-15000-factored on clean-3k"][2]
    assert _num(f15000) == pytest.approx(res["floors"]["clean-3k"]["15000"], abs=0.005)
    assert _num(rows["net7-soft on clean-648"][2]) == pytest.approx(res["floors"]["clean-648"]["648"], abs=0.005)
    assert "is a reinterpretation" in report and "0.50 m for the paper's net7" in report  # (1 - 0.833) x 3 m

    ds = store.Dataset(res["datasets"]["clean-18"]["path"])
    train, test = ds.split_ids("train"), ds.split_ids("test")
    same = np.abs(ds.poses["q"][test].astype(np.float64) @ ds.poses["q"][train].astype(np.float64).T) > 1 - 1e-9
    share = same.any(axis=1).mean()
    assert res["type2"]["net6"]["clean-18"]["test_attitudes_in_train"] == pytest.approx(share)
    assert f"{100 * share:.1f} % of clean-18's test images have an attitude" in report


def test_the_flight_rows_and_heads_are_labelled_as_what_they_are(tiny):
    """The paper's flight-image rows carry its numbers and say they were not rerun; the head comparison shows the
    JSON's numbers for both heads, and the paper's head run has no LayerNorm and dropout 0.5."""
    from jaxpose.paper.nets import PAPER

    res = json.loads((tiny / "results.json").read_text())
    report = (tiny / "report.md").read_text()
    rows = {r[0]: r for r in _table(report, "| method |")}
    for method, v in PAPER["flight_table"].items():
        r = rows[f"paper {method} (its Imitation-25, not rerun)"]
        assert [_num(c) for c in r[1:5]] == pytest.approx(v["E_R_deg"]) and _num(r[5]) == v["E_T_m"][0]
    assert _num(rows["paper net7 (its Imitation-25, not rerun)"][1]) == 82.18
    assert "folded so that q and -q give the same error" in report
    head6 = {r[0]: r for r in _table(report, "| net | clean |", after="## Heads compared")}
    for n, r in head6.items():
        mine, paper = r[1].split(" / ")
        assert _num(mine) == pytest.approx(100 * res["type1"][n]["clean"]["accuracy"], abs=HALF_TENTH)
        assert _num(paper) == pytest.approx(100 * res["heads"][n]["sets"]["clean"]["paper"]["accuracy"], abs=HALF_TENTH)
    for r in _table(report, "| net | test set | accuracy [%] |"):
        v = res["heads"][r[0]]["sets"][r[1]]
        assert _num(r[3].split(" / ")[1]) == pytest.approx(v["paper"]["E_R_deg"], abs=0.005)
    cfg = json.loads((tiny / "runs" / "net8-paperhead" / "run.json").read_text())["config"]
    assert cfg["norm"] is False and cfg["dropout"] == 0.5 and len(cfg["hidden"]) == 2
    for fig in ("discretisation.png", "clean648_labels.png"):
        assert fig in res["figures"] and (tiny / fig).stat().st_size > 0
    tested = {r[0]: r[-1] for r in _table(report, "| recipe | scale |")}
    assert tested["imitation-25"] == "all 25 (the whole set)"


# last: it rewrites the module's folder with net7 alone
def test_a_subset_of_nets_says_what_did_not_run(tiny):
    """--nets net7 into the same folder: the trained run is reused, the report names the nets left out and
    says nothing of net8's imitation montages."""
    res = reproduce("tiny", tiny, nets=("net7",), paper_head=(), refine=(), progress=False)
    report = (tiny / "report.md").read_text()
    assert set(res["runs"]) == {"net7"} and res["skipped"] == [n for n in NETS if n != "net7"]
    assert "**Not run in this report:** net1, net2" in report
    assert "Not trained with the paper's head in this report: net7." in report and not res["heads"]
    assert res["commands"][0].endswith("--nets net7 --paper-head --refine-nets")
    assert "Not refined in this report: net7." in report and not res["refined"]
    assert "net7 argmax" in report and "net8 gave no" not in report and "## Type 1" not in report
    assert "--nets net7" in res["commands"][0]
    with pytest.raises(ValueError, match="unknown network"):
        reproduce("tiny", tiny, nets=("net9",), progress=False)


def test_the_centred_variant_runs_only_on_a_trunk_that_has_a_centred_view(tmp_path):
    """By default a trunk without a centred view (AlexNet) leaves net8-15000-factored-centred out and runs the
    rest; named, the net is refused before any work, with the trunks that have one."""
    from jaxpose.paper.reproduce import default_nets

    paper = SCALES["paper"]
    assert "net8-15000-factored-centred" in default_nets(paper, "efficientnet")
    left = set(default_nets(paper, "efficientnet")) - set(default_nets(paper, "alexnet"))
    assert left == {"net8-15000-factored-centred"}
    assert "net8-15000-factored-centred" not in default_nets(SCALES["small"], "efficientnet")  # the scale's skip
    with pytest.raises(ValueError, match="centred view.*alexnet.*efficientnet, pixels"):
        reproduce("tiny", tmp_path, trunk="alexnet", nets=("net8", "net8-15000-factored-centred"), progress=False)
    assert not any(tmp_path.iterdir())  # refused before any dataset or run


def test_the_trunk_table_shows_the_zoom_variant_and_says_it_is_not_the_papers():
    from jaxpose.paper.report import trunks_section

    plain = {"efficientnet": {"accuracy": 0.9302, "weights": "ImageNet"}}
    zoom = {**plain, "efficientnet-zoom": {"accuracy": 0.94271, "weights": "ImageNet"}}
    text = "\n".join(trunks_section({"trunks": zoom}))
    rows = {r[0]: r for r in _table(text, "| trunk |")}
    assert rows["efficientnet"][2] == "93.0" and rows["efficientnet-zoom"][2] == "94.3"
    assert "`efficientnet-zoom` is jaxpose's variant" in text and "not the paper's protocol" in text
    assert "jaxpose's variant" not in "\n".join(trunks_section({"trunks": plain}))
    # the paper scale's trunk comparison trains it; the small scale leaves it out for the main job's time
    assert "efficientnet-zoom" in SCALES["paper"].compare_trunks
    assert "efficientnet-zoom" not in SCALES["small"].compare_trunks


def test_the_report_names_rows_resumed_from_records_whose_starts_were_not_checked(tiny):
    """A summary with records resumed unchecked (their starts not recorded: migrated records) is named in the refined
    table's note with how many; the tiny reproduction's own records all carry their starts, so its report has no
    such note."""
    from jaxpose.paper.report import unchecked_note

    some = {"images": 100, "records_unchecked": 37}
    note = unchecked_note({"net8": {"flight-1k": some, "clean-3k": {"images": 100, "records_unchecked": 0}}})
    assert "net8 on flight-1k (37 of 100)" in note and "clean-3k" not in note
    assert unchecked_note({"net7": {"clean-648": {"images": 5, "records_unchecked": 0}}}) == ""
    res = json.loads((tiny / "results.json").read_text())
    assert all(s["records_unchecked"] == 0 for sets in res["refined"].values() for s in sets.values())
    assert "predate the check of their starts" not in (tiny / "report.md").read_text()


def test_the_start_coverage_experiment_measures_what_the_refined_summary_does(tiny, tmp_path):
    """experiments/start_coverage.py on the images a refined folder holds (the same seed-0 subset) gives the
    summary's start coverage for the same view: the turned starts and the label attitudes alike."""
    mod = _experiment("start_coverage")
    # the folders' own summaries (a later test of this module rewrites results.json with fewer nets)
    s = json.loads((tiny / "refine" / "net8-flight-1k" / "summary.json").read_text())
    base = [str(tiny / "runs" / "net8"), s["dataset"], "--split", s["split"], "--limit", str(s["limit"])]
    base += ["--k", str(s["top_k"])]
    got = mod.main([*base, "--out", str(tmp_path / "c.json")])
    assert got["images"] == s["images"] and json.loads((tmp_path / "c.json").read_text()) == got
    shift = got["views"]["shift"]
    assert shift["starts"][f"top{s['top_k']}"] == pytest.approx(100 * s["starts"]["topk"])
    assert shift["label_attitudes"][f"top{s['top_k']}"] == pytest.approx(100 * s["starts"]["label_attitudes"]["topk"])
    assert set(got["views"]) == {"as-is", "shift", "turn", "shift+range", "turn+range"}
    assert all(v["starts"][f"top{s['top_k']}"] <= got["grid_bound"] for v in got["views"].values())
    # the range estimate behind +range reads the set's true ranges (6-14 m; test_ranging measures it on more images)
    lo, mid, hi = got["range_estimate_over_truth_p10_p50_p90"]
    assert 0.7 < lo <= mid <= hi < 1.45


def test_the_paired_comparison_counts_what_scipy_measures(tiny, tmp_path):
    """experiments/compare_refined.py on two folders of the same flight-1k images (net8's and
    net8-15000-factored's starts): each image's error from scipy's Rotation, counted by hand; A and B swap."""
    from jaxpose.datasets import store

    mod = _experiment("compare_refined")
    a, b = tiny / "refine" / "net8-flight-1k", tiny / "refine" / "net8-15000-factored-flight-1k"
    s = json.loads((a / "summary.json").read_text())
    ds = store.Dataset(s["dataset"])
    recs = {f: {r["id"]: r for r in map(json.loads, (f / "records.jsonl").read_text().splitlines())} for f in (a, b)}
    ids = sorted(set(recs[a]) & set(recs[b]))
    assert len(ids) == s["images"] == 2

    def deg(r):
        return _scipy_deg(r["q"], ds.poses["q"][r["id"]])

    within = 30.0  # the tiny scale's answers are rough: a wide bound (the counts must hold for any)
    good = {f: np.array([deg(recs[f][i]) < within for i in ids]) for f in (a, b)}
    got = mod.main([str(a), str(b), s["dataset"], "--within", str(within)])
    assert got["images"] == len(ids)
    assert got["A_only"] == int(np.sum(good[a] & ~good[b])) and got["B_only"] == int(np.sum(good[b] & ~good[a]))
    assert got["both"] == int(np.sum(good[a] & good[b])) and got["neither"] == int(np.sum(~good[a] & ~good[b]))
    assert got["mean_deg"]["A"] == pytest.approx(np.mean([deg(recs[a][i]) for i in ids]), abs=1e-6)
    assert sum(got["source"]["B"].values()) == len(ids)
    swapped = mod.main([str(b), str(a), s["dataset"], "--within", str(within)])
    assert (swapped["A_only"], swapped["B_only"]) == (got["B_only"], got["A_only"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no records"):
        mod.main([str(a), str(tmp_path / "empty"), s["dataset"]])
    # an image that B left without an answer is B's worst, as the refined summary scores it
    lost = {**recs[b], ids[0]: {**recs[b][ids[0]], "q": [float("nan")] * 4}}
    worse = mod.compare(recs[a], lost, ds.poses["q"], within)
    assert worse["beyond_20_deg"]["B"] == 1 + int(sum(deg(recs[b][i]) > 20 for i in ids[1:]))
    assert worse["mean_deg"]["B"] == pytest.approx(np.mean([180.0] + [deg(recs[b][i]) for i in ids[1:]]), abs=1e-6)


def test_the_converged_precision_counts_what_scipy_measures(tiny, tmp_path):
    """experiments/converged_precision.py on every refined folder of the tiny reproduction: each image's error from
    scipy's Rotation and the dataset's true pose, the converged flags from the records, counted by hand."""
    mod = _experiment("converged_precision")
    folders = _refined_folders(tiny)
    assert len(folders) >= 5

    over = (0.5, 1.0)  # the tiny scale's answers are rough: narrow bounds, so that some are wrong (any must hold)
    got = mod.main(
        [*map(str, folders), "--over", *map(str, over), "--scores", "0.5", "0.95", "--json", str(tmp_path / "p.json")]
        + ["--figure", str(tmp_path / "p.png")]
    )
    assert json.loads((tmp_path / "p.json").read_text())["folders"] == got["folders"]
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pooled = {"clean": [], "noisy": []}
    for f in folders:
        s, recs, err = _scipy_answers(f)
        rows = [(e, bool(r["converged"]), float(r["score"])) for e, r in zip(err, recs, strict=True)]
        pooled["noisy" if "gaussian" in Path(s["dataset"]).name else "clean"] += rows
        p = got["folders"][str(f)]
        assert p["images"] == len(recs) == s["images"]
        assert p["converged"] == sum(c for _, c, _ in rows)
        for d in over:
            assert p["converged_beyond"][f"{d:g}"] == sum(c and e > d for e, c, _ in rows), (f, d)
        assert p["right_not_converged"] == sum(not c and e < 2.0 for e, c, _ in rows)
        if p["converged"]:
            assert p["converged_mean_deg"] == pytest.approx(np.mean([e for e, c, _ in rows if c]), abs=1e-6)
        else:
            assert p["converged_mean_deg"] is None
    for kind, rows in pooled.items():
        if rows:
            assert got["pooled"][kind]["converged"] == sum(c for _, c, _ in rows)
    for t, st in zip((0.5, 0.95), got["stricter"], strict=True):
        rows = pooled["clean"]
        assert st["wrong_removed"] == sum(c and sc < t and e > 1.0 for e, c, sc in rows)
        assert st["wrong_left"] == sum(c and sc >= t and e > 1.0 for e, c, sc in rows)
        assert st["right_lost"] == sum(c and sc < t and e < 2.0 for e, c, sc in rows)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="not a refined folder"):
        mod.main([str(tmp_path / "empty")])


def test_the_error_distribution_is_what_scipy_measures(tiny, tmp_path):
    """experiments/error_cdf.py on every refined folder of the tiny reproduction: the share of images within each
    angle and the percentiles, from each record's answer against the dataset's true pose by scipy's Rotation."""
    mod = _experiment("error_cdf")
    folders = _refined_folders(tiny)
    got = mod.main([*map(str, folders), "--json", str(tmp_path / "d.json"), "--figure", str(tmp_path / "d.png")])
    assert json.loads((tmp_path / "d.json").read_text())["folders"] == got["folders"]
    assert (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for f in folders:
        s, _, err = _scipy_answers(f)
        d = got["folders"][str(f)]
        assert d["images"] == len(err) == s["images"]
        assert d["recipe"] in Path(s["dataset"]).name and d["name"] == f.name.removesuffix("-" + d["recipe"])
        for deg, share in d["within"].items():
            assert share == pytest.approx(np.mean(err <= float(deg)), abs=1e-12), (f, deg)
        for p, v in d["percentiles"].items():
            assert v == pytest.approx(np.percentile(err, int(p[1:])), abs=1e-4), (f, p)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="not a refined folder"):
        mod.main([str(tmp_path / "empty")])
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "summary.json").write_text(json.dumps({"per_image": {"E_R_deg": [], "id": []}}))
    with pytest.raises(SystemExit, match="has no refined images"):
        mod.main([str(tmp_path / "none")])
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "summary.json").write_text(json.dumps({"images": 3}))
    with pytest.raises(SystemExit, match="has no per-image errors"):
        mod.main([str(tmp_path / "old")])


def test_the_centring_gap_renders_the_poses_the_turned_camera_sees(tiny):
    """experiments/centring_gap.py: the centred poses put the body origin on the principal point at its range,
    keep the angle between any two body points' rays (a camera turned about its centre), and the script's
    shares are those of its own per-image counts."""
    from scipy.spatial.transform import Rotation

    from jaxpose.datasets import store
    from jaxpose.pose.camera import PAPER_CAMERA as cam

    mod = _experiment("centring_gap")
    ds_path = json.loads((tiny / "refine" / "net8-flight-1k" / "summary.json").read_text())["dataset"]
    ds = store.Dataset(ds_path)
    q, t = ds.poses["q"][:50], ds.poses["t"][:50]
    q2, t2 = mod.centred_poses(q, t)
    np.testing.assert_allclose(t2[:, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(t2[:, 2], np.linalg.norm(t, axis=1), rtol=1e-12)
    points = np.array([[0.4, 0.0, 0.0], [0.0, -0.3, 0.2], [0.5, 0.5, -0.1]])  # body points (m)

    def rays(qq, tt):  # unit rays (N, P, 3) in the camera to the body points, through scipy's Rotation
        r = Rotation.from_quat(qq[:, [1, 2, 3, 0]])
        x = np.stack([r.apply(p) for p in points], axis=1) + tt[:, None, :]
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    a, b = rays(q, t), rays(q2, t2)
    np.testing.assert_allclose(np.einsum("npi,nqi->npq", a, a), np.einsum("npi,nqi->npq", b, b), atol=1e-12)
    origin_off = np.hypot(cam.fx * t[:, 0] / t[:, 2], cam.fy * t[:, 1] / t[:, 2])
    got = mod.main([str(tiny / "runs" / "net8"), ds_path, "--limit", "8"])
    assert got["images"] == 8 and 0 <= got["top5_view"] <= 100 and 0 <= got["top5_turned_renders"] <= 100
    rows = got["by_origin_offset_px"].values()
    assert sum(r[0] for r in rows) == 8
    assert sum(r[0] * r[1] for r in rows) / 8 == pytest.approx(got["top5_view"])
    assert sum(r[0] * r[2] for r in rows) / 8 == pytest.approx(got["top5_turned_renders"])
    assert origin_off.max() > 10  # flight-1k's targets lie off centre: the set is the one the script is for


def test_refinement_in_worker_processes_gives_one_processs_records(tiny, tmp_path):
    """refine_split's spawned workers (eight images or more) write the records one process writes, on the
    reproduction's own net8 and flight-like set (everything but the timings)."""
    from jaxpose.datasets import store
    from jaxpose.pipeline import RECORDS, refine_split
    from jaxpose.refine import RefineConfig

    ds = store.Dataset(json.loads((tiny / "refine" / "net8-flight-1k" / "summary.json").read_text())["dataset"])
    records = {}
    for processes in (1, 2):
        out = tmp_path / f"x{processes}"
        quick = RefineConfig().without_fallbacks()
        refine_split(tiny / "runs" / "net8", ds, out, limit=8, k=2, config=quick, processes=processes, progress=False)
        lines = [json.loads(line) for line in (out / RECORDS).read_text().splitlines()]
        records[processes] = {r["id"]: {k: v for k, v in r.items() if k != "seconds"} for r in lines}
    assert len(records[1]) == 8
    assert records[2] == records[1]


def test_records_are_resumed_only_under_the_settings_they_were_made_with_and_only_when_usable(tiny, tmp_path):
    """Another RefineConfig sets every record aside (kept in records.replaced.jsonl) and refines again; a record
    whose quaternion is not unit is set aside and refined again; a folder whose records predate settings.json is
    resumed and its summary says the settings were not checked."""
    from jaxpose.datasets import store
    from jaxpose.pipeline import RECORDS, REPLACED, refine_split
    from jaxpose.refine import RefineConfig

    ds = store.Dataset(json.loads((tiny / "refine" / "net8-flight-1k" / "summary.json").read_text())["dataset"])
    out, quick = tmp_path / "out", RefineConfig().without_fallbacks()

    def run(config):
        return refine_split(tiny / "runs" / "net8", ds, out, limit=3, k=2, config=config, processes=1, progress=False)

    def records():
        return [json.loads(line) for line in (out / RECORDS).read_text().splitlines()]

    first = run(quick)
    assert first["settings_checked"] and first["records_replaced"] == 0 and (out / "settings.json").exists()
    made = records()
    assert run(quick)["records_replaced"] == 0 and records() == made  # same settings: all resumed
    other = run(quick.replace(keep=2))
    assert other["records_replaced"] == 3 and len((out / REPLACED).read_text().splitlines()) == 3
    assert json.loads((out / "settings.json").read_text())["refine_config"]["keep"] == 2
    recs = records()
    recs[0]["q"] = [0.5, 0.5, 0.5, 0.6]  # not unit
    (out / RECORDS).write_text("".join(json.dumps(r) + "\n" for r in recs))
    again = run(quick.replace(keep=2))
    assert again["records_replaced"] == 1 and len((out / REPLACED).read_text().splitlines()) == 4
    assert abs(np.linalg.norm(next(r for r in records() if r["id"] == recs[0]["id"])["q"]) - 1) < 1e-6
    (out / "settings.json").unlink()
    older = run(quick)  # records from before settings.json: resumed as they are, counted
    assert older["records_replaced"] == 0 and not older["settings_checked"] and not (out / "settings.json").exists()
