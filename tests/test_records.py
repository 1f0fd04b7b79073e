"""The refined records' format (jaxpose.pipeline.records): format 1 of each vintage migrates to format 2, the
reader takes only format 2 and names the migration, and the migration loses nothing and runs once."""

import json

import pytest

from jaxpose.pipeline import FIELDS, RECORD_FORMAT, RecordFormatError, migrate_records, read_records, upgrade

# what jaxpose wrote, release by release, before records had a version (keys taken from committed records)
FIRST = {"id": 3, "q": [1.0, 0, 0, 0], "t": [0, 0, 9.0], "score": 0.9, "converged": True, "reason": "", "best": 0}
FIRST |= {"seconds": 0.4}
WITH_FIT = FIRST | {"iou": 0.9, "ncc": 0.99, "chamfer": 0.1, "inliers": 0.8, "tried": [], "source": "starts"}
WITH_SHIFT = WITH_FIT | {"view_shift": [2, -1]}
WITH_VIEW = WITH_SHIFT | {"view": "turn", "view_shift": None, "view_turn": [1.0, 0, 0, 0], "view_zoom": 1.2}
WITH_CENTROID = WITH_VIEW | {"centroid": [113.0, 110.5]}
LAST = WITH_CENTROID | {"start_attitudes": [5, 9], "start_ranges": [9.0, 10.0]}


@pytest.mark.parametrize(
    "old, view, unrecorded",
    [
        (FIRST, "as-is", ["iou", "ncc", "chamfer", "inliers", "tried", "source", "centroid"]),
        (WITH_FIT, "as-is", ["centroid"]),
        (WITH_SHIFT, "shift", ["centroid"]),
        (WITH_VIEW, "turn", ["centroid"]),
        (WITH_CENTROID, "turn", []),
        (LAST, "turn", []),
    ],
)
def test_each_vintage_of_format_1_upgrades_to_every_field_with_what_was_not_recorded_named(old, view, unrecorded):
    new = upgrade(old)
    starts = [] if "start_attitudes" in old else ["start_attitudes", "start_ranges"]
    assert new["format"] == RECORD_FORMAT and new["unrecorded"] == unrecorded + starts
    assert list(new) == [*FIELDS, "format", "unrecorded"] and new["view"] == view
    assert all(new[k] == v for k, v in old.items())  # nothing the writer recorded changes
    assert all(new[k] is None for k in new["unrecorded"])
    if "view_shift" not in old:  # before the centred view: the image as it is, never moved
        assert (new["view_shift"], new["view_turn"], new["view_zoom"]) == (None, None, 1.0)
    assert upgrade(new) == new


def test_the_reader_takes_format_2_only_and_names_the_command_that_migrates(tmp_path):
    path = tmp_path / "records.jsonl"
    path.write_text(json.dumps(upgrade(LAST)) + "\n" + json.dumps(WITH_FIT | {"id": 4}) + "\n")
    with pytest.raises(RecordFormatError, match=r"records.jsonl, line 2: a record of format 1, not 2.*migrate-records"):
        read_records(path)
    path.write_text(json.dumps({**upgrade(LAST), "format": 2, "source": None} | {"id": 5}) + "\n")
    assert read_records(path)[5]["source"] is None
    broken = {k: v for k, v in upgrade(LAST).items() if k != "centroid"}
    path.write_text(json.dumps(broken) + "\n")
    with pytest.raises(RecordFormatError, match="without \\['centroid'\\]"):
        read_records(path)


def test_migration_rewrites_both_files_keeps_a_torn_line_and_runs_once(tmp_path):
    records = [FIRST | {"id": i} for i in range(3)]
    torn = '{"id": 9, "q": [1, 0'
    (tmp_path / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records) + torn + "\n")
    aside = WITH_SHIFT | {"replaced_at": "2026-12-01T00:00:00Z"}
    (tmp_path / "records.replaced.jsonl").write_text(json.dumps(aside) + "\n")
    assert migrate_records(tmp_path) == {"upgraded": 4, "current": 0}
    done = read_records(tmp_path / "records.jsonl")
    assert sorted(done) == [0, 1, 2] and all(done[i]["q"] == FIRST["q"] for i in done)
    assert (tmp_path / "records.jsonl").read_text().splitlines()[-1] == torn  # not a record: kept as it was
    set_aside = json.loads((tmp_path / "records.replaced.jsonl").read_text())
    assert set_aside["replaced_at"] == aside["replaced_at"] and set_aside["view"] == "shift"
    before = (tmp_path / "records.jsonl").read_bytes()
    assert migrate_records(tmp_path) == {"upgraded": 0, "current": 4}
    assert (tmp_path / "records.jsonl").read_bytes() == before
    with pytest.raises(RecordFormatError, match="not a refinement record"):
        upgrade({"id": 1, "q": [1.0, 0, 0, 0]})
