import json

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
    assert main(["demo", "18", "--samples", "1000"]) == 0
    out = capsys.readouterr().out
    assert "| 18 | 18 | {3, 5, 9} | 6 | 1 |" in out
