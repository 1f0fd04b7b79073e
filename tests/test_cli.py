import json

import pytest

from jaxpose.cli import main


def test_grids_command_prints_the_levels_as_json(capsys):
    assert main(["grids", "6", "648", "--samples", "2000", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["labels"] for r in rows] == [6, 648]
    assert rows[1]["floor_roll0_mean_deg"] < rows[0]["floor_roll0_mean_deg"]


def test_grids_command_names_a_bad_level(capsys):
    assert main(["grids", "7"]) == 2
    assert "unknown pose-grid preset '7'" in capsys.readouterr().err


def test_demo_prints_a_markdown_table(capsys):
    assert main(["grids", "18", "--samples", "1000"]) == 0
    out = capsys.readouterr().out
    assert "| 18 | 18 | {3, 5, 9} | 6 | 1 |" in out


def test_montage_writes_a_png_of_the_poses(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "m.png"
    assert main(["montage", "--out", str(out), "--locations", "3", "--ranges", "3", "6", "--size", "64"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    with Image.open(out) as im:
        assert im.width > 3 * 100 and im.height > 2 * 100


def test_montage_refuses_bad_values(tmp_path, capsys):
    assert main(["montage", "--out", str(tmp_path / "x.png"), "--ranges", "-3"]) == 2
    assert "--ranges must be positive" in capsys.readouterr().err
    assert main(["montage", "--out", str(tmp_path / "x.png"), "--model", str(tmp_path / "none.obj")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_train_refuses_a_bad_max_train(tmp_path, capsys):
    for bad, message in (("lots", "expected a count or 'all', got 'lots'"), ("-5", "expected a count >= 0")):
        with pytest.raises(SystemExit) as e:
            main(["train", str(tmp_path), "--out", str(tmp_path / "run"), "--max-train", bad])
        assert e.value.code == 2 and message in capsys.readouterr().err
