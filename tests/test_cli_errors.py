"""Every command, given a bad path or a bad number, answers with one line ``jaxpose <command>: error: ...`` and
exit code 2, before doing any work, and never with a traceback."""

import pytest

from jaxpose.cli import main


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    a_file = root / "a_file"
    a_file.write_text("not a folder")
    return {
        "file": str(a_file),
        "dir": str(root),
        "missing": str(root / "missing"),
        "missing_dir": str(root / "no" / "x.png"),
    }


CASES = [
    # bad paths
    ("montage", ["--model", "{missing}.obj", "--locations", "2", "--ranges", "3"], "no such file"),
    ("montage", ["--out", "{missing_dir}"], "does not exist"),
    ("montage", ["--out", "{dir}"], "is a folder"),
    ("synth", ["clean", "--out", "{file}"], "is a file, expected a folder"),
    ("synth", ["clean", "--model", "{missing}.obj", "--out", "{missing}"], "no such file"),
    ("merge", ["{missing}"], "no such folder"),
    ("merge", ["{dir}"], "no parts/part-"),
    ("train", ["{missing}", "--out", "{missing}"], "manifest.json: missing"),
    ("train", ["{dir}", "--out", "{file}"], "is a file"),
    ("eval", ["{missing}", "{missing}"], "no such folder"),
    ("eval", ["{dir}", "{missing}"], "manifest.json: missing"),
    ("eval", ["{dir}", "{dir}", "--json", "{dir}"], "is a folder"),
    ("reproduce", ["--out", "{file}"], "is a file"),
    ("verify", ["{missing}"], "no such folder"),
    ("verify", ["{file}"], "no such folder"),
    ("export-speed", ["{missing}", "{missing}"], "no such folder"),
    ("export-speed", ["{dir}", "{file}"], "is a file"),
    ("import-speed", ["{missing}", "{missing}"], "no such folder"),
    ("import-speed", ["{dir}", "{missing}"], "no train.json, val.json or test.json"),
    ("augment-roll", ["{missing}", "{missing}"], "no such folder"),
    ("augment-roll", ["{dir}", "{missing}"], "manifest.json: missing"),
    ("augment-roll", ["{dir}", "{file}"], "is a file"),
    # bad numbers
    ("grids", ["--samples", "0"], "expected an integer >= 1, got 0"),
    ("grids", ["--samples", "1000000000000000"], "GiB of memory"),
    ("grids", ["7"], "unknown pose-grid preset '7'"),
    ("grids", ["--seed", "-1"], "expected an integer from 0 to 9223372036854775807"),
    ("grids", ["--seed", str(2**64)], "expected an integer from 0 to 9223372036854775807, got 18446744073709551616"),
    ("montage", ["--locations", "0"], "expected an integer >= 2"),
    ("montage", ["--locations", "1"], "expected an integer >= 2, got 1"),
    ("montage", ["--msaa", "-1"], "expected one of 0, 1, 2, 4, 8, 16"),
    ("montage", ["--msaa", "3"], "expected one of 0, 1, 2, 4, 8, 16, got 3"),
    ("montage", ["--size", "200000"], "expected an integer from 8 to 8192, got 200000"),
    ("montage", ["--size", "x"], "expected an integer from 8 to 8192, got 'x'"),
    ("montage", ["--fov", "200", "--locations", "2", "--ranges", "3"], "field of view must be in (0, 180)"),
    ("synth", ["clean", "--scale", "1e9", "--out", "{missing}"], "camera locations per sphere; at most"),
    ("synth", ["clean", "--scale", "0", "--out", "{missing}"], "scale must be a positive number"),
    ("synth", ["clean", "--seed", "-3", "--out", "{missing}"], "expected an integer from 0 to"),
    ("synth", ["clean", "--shard-size", "0", "--out", "{missing}"], "expected an integer >= 1"),
    ("synth", ["clean", "--n", "1", "--out", "{missing}"], "n must be an integer >= 2"),
    ("synth", ["clean", "--images", "5", "--out", "{missing}"], "clean is a pose grid (--n)"),
    ("synth", ["flight-train", "--images", "0", "--out", "{missing}"], "expected an integer >= 1, got 0"),
    ("synth", ["flight-train", "--images", "5", "--trajectories", "9", "--out", "{missing}"], "from 1 to the image"),
    ("synth", ["clean", "--appearance", "sunny", "--out", "{missing}"], "invalid choice: 'sunny'"),
    ("train", ["{dir}", "--out", "{missing}", "--hidden", "0"], "expected an integer >= 1, got 0"),
    ("train", ["{dir}", "--out", "{missing}", "--batch-size", "0"], "expected an integer >= 1"),
    ("train", ["{dir}", "--out", "{missing}", "--lr", "-1"], "expected a finite number in (0, inf]"),
    ("train", ["{dir}", "--out", "{missing}", "--dropout", "1.5"], "expected a finite number in [0, 1)"),
    ("train", ["{dir}", "--out", "{missing}", "--epochs", "nan"], "expected an integer >= 1, got 'nan'"),
    ("train", ["{dir}", "--out", "{missing}", "--tune-blocks", "-1"], "expected an integer >= 0, got -1"),
    ("train", ["{dir}", "--out", "{missing}", "--tune-blocks", "12"], "tune_blocks must be an integer from 0 to 11"),
    ("train", ["{dir}", "--out", "{missing}", "--trunk", "pixels", "--tune-blocks", "2"], "trunk 'pixels' has none"),
    ("eval", ["{dir}", "{dir}", "--topk", "0"], "expected an integer >= 1"),
    ("reproduce", ["--scale", "huge"], "invalid choice: 'huge'"),
    ("export-speed", ["{dir}", "{missing}", "--splits", "nope"], "invalid choice: 'nope'"),
    ("import-speed", ["{dir}", "{missing}", "--levels", "7"], "invalid choice: '7'"),
    ("import-speed", ["{dir}", "{missing}", "--seed", "-1"], "expected an integer from 0 to"),
    ("augment-roll", ["{dir}", "{missing}", "--copies", "0"], "expected an integer >= 1, got 0"),
    ("augment-roll", ["{dir}", "{missing}", "--first", "-2"], "expected an integer >= 1"),
    ("augment-roll", ["{dir}", "{missing}", "--seed", "x"], "expected an integer from 0 to"),
]


@pytest.mark.parametrize("command,args,message", CASES, ids=[f"{c}-{i}" for i, (c, _, _) in enumerate(CASES)])
def test_a_bad_input_is_one_line_and_exit_2(paths, capsys, command, args, message):
    argv = [command, *(a.format(**paths) for a in args)]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own refusals exit from inside parse_args
        code = e.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (argv, err)
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith(f"jaxpose {command}: error: "), lines
    assert message in lines[0], lines[0]
