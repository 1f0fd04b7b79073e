import json

import numpy as np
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


def _text_lines(band: np.ndarray) -> int:
    """How many lines of dark text a white band of a grayscale picture holds (runs of rows with dark pixels)."""
    inked = (band < 128).any(axis=1)
    return int(np.sum(inked[1:] & ~inked[:-1]) + inked[0]) if len(inked) else 0


def test_montage_captions_are_inside_the_picture_and_clear_of_the_next_row(tmp_path):
    """Two-line captions under a one-row and a two-row montage of mostly black 227 x 227 images: both lines of
    every caption are inside the saved PNG and between a tile and the next row's tile (none cut, none covered)."""
    from PIL import Image

    from jaxpose.paper.figures import montage

    images = np.zeros((12, 227, 227), np.uint8)
    images[:, 100:120, 100:130] = 90
    for n in (4, 12):
        caps = ["#2 ratio 1.4\nE_R 36.2 deg E_T 0.53 m"] * n
        path = montage(images[:n], caps, tmp_path / f"m{n}.png", cols=6, crop=64, title="a title")
        g = np.asarray(Image.open(path).convert("L"), np.float64)
        tile = (g < 30).mean(axis=1) > 0.3  # rows through the black tiles
        edges = np.flatnonzero(np.diff(tile.astype(int)))  # tile rows start (+1) and end (-1)
        ends = [e for e in edges if tile[e] and not tile[e + 1]]
        starts = [e + 1 for e in edges if not tile[e] and tile[e + 1]]
        assert len(ends) == -(-n // 6)
        for k, end in enumerate(ends):
            stop = starts[k + 1] if k + 1 < len(starts) else len(g)
            assert _text_lines(g[end + 1 : stop]) == 2, f"row {k}: a caption line is cut off or covered"


def test_reproduce_help_names_the_nets_it_refines_by_default(capsys):
    """The --refine-nets help says which nets are refined when it is not given: every net of REFINED, none other."""
    from jaxpose.paper.nets import NETS, REFINED

    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    start = text.rindex("--refine-nets")  # the option's own entry, after the usage line
    said = text[start : text.index("no refinement", start)]
    named = {n for n in NETS if f" {n}," in said or f" {n} " in said}
    assert named == set(REFINED)


def test_refine_is_its_own_command_and_the_old_eval_refine_spelling_says_where_it_went(tmp_path, capsys):
    """``jaxpose refine`` has the options that ``eval --refine`` had; ``eval`` keeps the classifier's metrics only;
    ``eval ... --refine`` still parses as ``refine`` and says so."""
    from jaxpose.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["refine", str(tmp_path), "data", "--top-k", "3", "--view", "turn+range"])
    assert (args.command, args.topk, args.view, args.no_fallbacks) == ("refine", 3, "turn+range", False)
    with pytest.raises(SystemExit):
        parser.parse_args(["eval", str(tmp_path), "data", "--limit", "5"])  # a refine option, not an eval one
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["eval", str(tmp_path / "missing"), "data", "--refine", "--limit", "5"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert "now its own command, `jaxpose refine`" in err and "missing" in err
