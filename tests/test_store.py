"""The dataset folder: resumable writing after kill -9, checksums, merging writers, the batch reader."""

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxpose.cli import main
from jaxpose.datasets import store


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _synth_cmd(out, *extra):
    args = ["synth", "clean", "--scale", "0.1", "--shard-size", "8", "--processes", "1", "--out", str(out)]
    return [sys.executable, "-m", "jaxpose.cli", *args, *extra]


def test_kill_9_then_resume_gives_the_same_bytes(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(_synth_cmd(whole), check=True, capture_output=True)
    proc = subprocess.Popen(_synth_cmd(killed), start_new_session=True, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (killed / "images" / "shard-00003.npy").exists():
        assert time.time() < deadline and proc.poll() is None, "the writer ended before it could be killed"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the writer and its render workers, mid-shard
    proc.wait()
    assert not (killed / "manifest.json").exists()
    assert store.verify(killed)[0].endswith("(unfinished: writers left parts/ but no manifest)")
    with pytest.raises(store.StoreError, match="not a finished dataset"):
        store.Dataset(killed)
    subprocess.run(_synth_cmd(killed), check=True, capture_output=True)
    assert store.verify(killed) == []
    assert _files(killed) == _files(whole)


def test_separate_writers_merge_into_one_dataset(tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    common = ["synth", "clean", "--scale", "0.02", "--shard-size", "8", "--processes", "1"]
    assert main([*common, "--out", str(whole)]) == 0
    assert main([*common, "--out", str(parts), "--shard", "1", "--num-shards", "2"]) == 0
    assert not (parts / "manifest.json").exists()  # half the shards so far
    assert main([*common, "--out", str(parts), "--shard", "0", "--num-shards", "2"]) == 0
    assert store.verify(parts) == []
    a, b = store.Dataset(whole), store.Dataset(parts)
    np.testing.assert_array_equal(a.images(np.arange(len(a))), b.images(np.arange(len(b))))
    assert [s["sha256"] for s in a.manifest["shards"]] == [s["sha256"] for s in b.manifest["shards"]]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("small") / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(out)]) == 0
    return out


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _rewrite(folder: Path, manifest: dict) -> None:
    """Write an edited manifest with its digest made to match (as a careful forger would), so that what is checked
    next is the edit itself."""
    manifest["digest"] = store.manifest_digest(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_truncated_and_altered_shards_are_named(small, tmp_path, capsys):
    bad = _copy(small, tmp_path / "bad")
    shard1 = bad / "images" / "shard-00001.npy"
    shard1.write_bytes(shard1.read_bytes()[:-100])  # truncated
    shard2 = bad / "images" / "shard-00002.npy"
    data = bytearray(shard2.read_bytes())
    data[-5] ^= 0xFF  # one byte altered
    shard2.write_bytes(bytes(data))
    (bad / "images" / "shard-00000.npy").unlink()
    problems = store.verify(bad)
    assert any("shard-00000.npy: missing" in p for p in problems)
    assert any("shard-00001.npy: truncated" in p for p in problems)
    assert any("shard-00002.npy: checksum differs" in p for p in problems)
    assert main(["verify", str(bad)]) == 1
    assert "shard-00001.npy: truncated" in capsys.readouterr().out
    with pytest.raises(store.StoreError, match="shard-00000.npy: missing"):
        store.Dataset(bad)
    assert main(["verify", str(small)]) == 0
    assert "OK (32 images in 4 shards" in capsys.readouterr().out


@pytest.mark.parametrize(
    "name,refusal",
    [
        ("../elsewhere.npy", "shard file: '../elsewhere.npy' leaves"),
        ("/etc/hostname", "shard file: '/etc/hostname' leaves"),
        ("images/../../x.npy", "leaves"),
        (7, r"shard 0 must be \{file, start, count, sha256\}"),
    ],
)
def test_manifest_paths_that_leave_the_folder_are_refused(small, tmp_path, name, refusal):
    """A manifest's file names are resolved against its folder: one that leaves it (or is not a name) is named,
    by verify and by opening, and nothing outside is read, even when that file exists and is a valid shard."""
    bad = _copy(small, tmp_path / "bad")
    outside = tmp_path / "elsewhere.npy"
    outside.write_bytes((bad / "images" / "shard-00000.npy").read_bytes())
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["shards"][0]["file"] = name
    _rewrite(bad, manifest)
    problems = store.verify(bad)
    assert any(re.search(refusal, p) for p in problems), problems
    with pytest.raises(store.StoreError, match=refusal):
        store.Dataset(bad)
    manifest["shards"][0]["file"] = "images/shard-00000.npy"
    manifest["poses"]["file"] = "../poses.npy"
    _rewrite(bad, manifest)
    assert any("poses file" in p for p in store.verify(bad))


def test_a_symbolic_link_out_of_the_folder_is_refused(small, tmp_path):
    bad = _copy(small, tmp_path / "bad")
    shard = bad / "images" / "shard-00001.npy"
    target = tmp_path / "outside.npy"
    shard.rename(target)
    shard.symlink_to(target)
    with pytest.raises(store.StoreError, match="leaves"):
        store.Dataset(bad)


def test_a_folder_of_another_dataset_is_refused(small, tmp_path, capsys):
    other = _copy(small, tmp_path / "other")
    assert main(["synth", "clean", "--scale", "0.03", "--shard-size", "10", "--out", str(other)]) == 2
    assert "holds another dataset" in capsys.readouterr().err


def test_invalid_synth_values_stop_before_any_work(tmp_path, capsys):
    out = tmp_path / "never"
    for args, fault in (
        (["--n", "0"], "n must be an integer >= 2"),
        (["--m", "0"], "m must be an integer >= 1"),
        (["--radii", "-3"], "radii must be finite and > 0"),
        (["--fov", "180"], "field of view must be in (0, 180)"),
        (["--scale", "0"], "scale must be a positive number"),
        (["--shard", "2", "--num-shards", "2"], "need 0 <= --shard < --num-shards"),
    ):
        assert main(["synth", "clean", "--out", str(out), *args]) == 2
        assert fault in capsys.readouterr().err
    assert main(["synth", "cleen", "--out", str(out)]) == 2
    assert "unknown recipe 'cleen'" in capsys.readouterr().err
    assert not out.exists()


def test_batches_cover_a_split_once_per_epoch(small):
    ds = store.Dataset(small)
    train = set(ds.split_ids("train").tolist())
    seen = [b["ids"] for b in ds.batches("train", 5, level="6", seed=1, epoch=0)]
    flat = np.concatenate(seen)
    assert sorted(flat.tolist()) == sorted(train) and len(flat) == len(train)
    again = np.concatenate([b["ids"] for b in ds.batches("train", 5, level="6", seed=1, epoch=0)])
    other = np.concatenate([b["ids"] for b in ds.batches("train", 5, level="6", seed=1, epoch=1)])
    np.testing.assert_array_equal(flat, again)
    assert not np.array_equal(flat, other)
    batch = next(ds.batches("test", 4, level="6", shuffle=False))
    direct = np.concatenate([np.load(small / s["file"]) for s in ds.manifest["shards"]])
    np.testing.assert_array_equal(batch["images"], direct[batch["ids"]])
    np.testing.assert_array_equal(batch["labels"], ds.poses["label_6"][batch["ids"]])
    # readable with numpy and json alone
    manifest = json.loads((small / "manifest.json").read_text())
    assert manifest["count"] == len(np.load(small / "poses.npy"))


def test_writers_on_separate_machines_merge_after_gathering(tmp_path):
    import shutil

    common = ["synth", "clean", "--scale", "0.02", "--shard-size", "8", "--processes", "1", "--num-shards", "2"]
    a, b = tmp_path / "machine-a", tmp_path / "machine-b"
    assert main([*common, "--shard", "0", "--out", str(a)]) == 0
    assert main([*common, "--shard", "1", "--out", str(b)]) == 0
    assert not (a / "manifest.json").exists()
    assert main(["merge", str(a)]) == 2  # shards of writer 1 are not there yet
    for f in [*(b / "images").glob("*.npy"), *(b / "parts").glob("*.json")]:  # rsync b into a
        shutil.copy(f, a / f.parent.name / f.name)
    assert main(["merge", str(a)]) == 0
    assert store.verify(a) == []


def _gathered(tmp_path, seed_b="0"):
    """Writer 0 of two on one machine, writer 1 (of ``--seed seed_b``) on another, then b's files copied into a."""
    import shutil

    common = ["synth", "clean", "--scale", "0.02", "--shard-size", "8", "--processes", "1", "--num-shards", "2"]
    a, b = tmp_path / "machine-a", tmp_path / "machine-b"
    assert main([*common, "--shard", "0", "--out", str(a)]) == 0
    assert main([*common, "--shard", "1", "--seed", seed_b, "--out", str(b)]) == 0
    for f in [*(b / "images").glob("*.npy"), *(b / "parts").glob("*.json")]:
        shutil.copy(f, a / f.parent.name / f.name)
    return a


def test_merge_refuses_the_parts_of_two_datasets(tmp_path, capsys):
    """Writers run with different seeds make parts of two datasets: merging them would pair one pose table with
    the other's images. The part of the other dataset is named with the field that differs; no manifest."""
    a = _gathered(tmp_path, seed_b="1")
    assert main(["merge", str(a)]) == 2
    err = capsys.readouterr().err
    assert "part-1-of-2.json: a part of another dataset: its 'params'" in err
    assert not (a / "manifest.json").exists()


def test_merge_refuses_another_pose_table_and_foreign_shard_records(tmp_path, capsys):
    a = _gathered(tmp_path)
    part = a / "parts" / "part-1-of-2.json"
    record = json.loads(part.read_text())
    assert record["poses_sha256"] == hashlib.sha256((a / "poses.npy").read_bytes()).hexdigest()
    foreign = dict(record, poses_sha256="0" * 64)
    part.write_text(json.dumps(foreign))
    assert main(["merge", str(a)]) == 2
    assert "part-1-of-2.json: written against another pose table" in capsys.readouterr().err
    foreign = dict(record, done={**record["done"], "2": record["done"]["1"]})  # shard 2 is writer 0's
    part.write_text(json.dumps(foreign))
    assert main(["merge", str(a)]) == 2
    assert "records shard '2', which is not one of writer 1's of 2" in capsys.readouterr().err
    part.write_text(json.dumps(record))
    assert main(["merge", str(a)]) == 0
    assert store.verify(a) == []


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_merge_checks_every_gathered_shard_against_its_writer(tmp_path, capsys, damage):
    """A shard altered or cut short on its way between machines is refused before the manifest vouches for it."""
    a = _gathered(tmp_path)
    shard = a / "images" / "shard-00001.npy"
    data = bytearray(shard.read_bytes())
    if damage == "flip":
        data[-5] ^= 0x10
    else:
        del data[-100:]
    shard.write_bytes(bytes(data))
    assert main(["merge", str(a)]) == 2
    err = capsys.readouterr().err
    want = "its bytes differ from the checksum its writer recorded" if damage == "flip" else "truncated or padded"
    assert "shard-00001.npy: " in err and want in err and "run its writer again (--shard 1)" in err
    assert not (a / "manifest.json").exists()


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("count", "32", "'count' must be a count >= 0"),
        ("image_shape", [227], r"'image_shape' must be \[H, W\]"),
        ("shards", {"a": 1}, "'shards' must be a list"),
        ("levels", {"6": {"num_labels": "six"}}, "'levels' must be"),
        ("format", "jaxpose-dataset/0", "format 'jaxpose-dataset/0'"),
        ("image_dtype", "float32", "'image_dtype' must be 'uint8'"),
        ("num_shards", 0, "'num_shards' must be a count > 0"),
        ("levels", {"6": {"num_labels": 7}}, "level '6' says num_labels = 7, the preset grid '6' has 6"),
        ("levels", {"x": {"num_labels": 10**400}}, "level 'x' has 1000000000"),
        ("params", [], "'params' must be an object"),
    ],
)
def test_manifests_with_wrong_types_are_named(small, tmp_path, field, value, message):
    bad = _copy(small, tmp_path / "bad")
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest[field] = value
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(store.StoreError, match=rf"manifest.json: {message}"):
        store.Dataset(bad)
    assert any(re.search(message, p) for p in store.verify(bad))
    (bad / "manifest.json").write_text('{"format": ')
    with pytest.raises(store.StoreError, match=r"manifest.json: not valid JSON \(line 1 column 12"):
        store.Dataset(bad)


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("camera", {"width": 227, "height": 227, "fx": "402", "fy": 402.0, "cx": 113.0, "cy": 113.0}, "not a camera"),
        ("camera", {"width": 200, "height": 227, "fx": 402.0, "fy": 402.0, "cx": 113.0, "cy": 113.0}, "200 x 227"),
        ("camera", {"width": 227}, "not a camera"),
        ("lighting", {"sun": "x"}, "not a lighting"),
        ("lighting", {"sun": [0, 0, 0]}, "not a lighting .*sun must be a finite non-zero 3-vector"),
    ],
)
def test_manifests_whose_camera_or_lighting_cannot_be_used_are_refused_on_opening(
    small, tmp_path, field, value, message
):
    """The camera and lighting the refiner and the exporters read later are checked when the dataset opens."""
    bad = _copy(small, tmp_path / "bad")
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["params"][field] = value
    _rewrite(bad, manifest)
    with pytest.raises(store.StoreError, match=rf"manifest.json: 'params.{field}' .*{message}"):
        store.Dataset(bad)


@pytest.mark.parametrize(
    "column,value,message",
    [
        ("q", np.nan, "record 3 has a quaternion that is not unit and finite"),
        ("q", 0.0, "record 3 has a quaternion that is not unit and finite"),
        ("t", np.inf, "record 3 has a translation that is not finite"),
        ("label_6", 6, "record 3 has label 6 at level 6, outside 0..5"),
        ("label_6", -1, "record 3 has label -1 at level 6"),
    ],
)
def test_pose_tables_with_bad_records_are_named(small, tmp_path, column, value, message):
    """NaN poses and labels outside their level are refused on opening, naming the record (they used to train as
    a NaN loss)."""
    bad = _copy(small, tmp_path / "bad")
    table = np.load(bad / "poses.npy")
    table[column][3] = value
    np.save(bad / "poses.npy", table)
    with pytest.raises(store.StoreError, match=message):
        store.Dataset(bad)


def test_resume_renders_again_what_it_cannot_trust(small, tmp_path):
    """A rerun re-checks what it adopts: a recorded shard whose bytes changed, and a shard file that no record
    vouches for (even of the right size and header), are rendered again; the folder ends as the genuine one."""
    bad = _copy(small, tmp_path / "bad")
    (bad / "manifest.json").unlink()
    shard = bad / "images" / "shard-00001.npy"
    data = bytearray(shard.read_bytes())
    data[-3] ^= 0xFF
    shard.write_bytes(bytes(data))  # altered, same size: passed verify and resume before
    part = bad / "parts" / "part-0-of-1.json"
    record = json.loads(part.read_text())
    del record["done"]["2"]  # shard 2's file stays, without a record
    other = bad / "images" / "shard-00002.npy"
    data = bytearray(other.read_bytes())
    data[-7] ^= 0x0F
    other.write_bytes(bytes(data))
    part.write_text(json.dumps(record))
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(bad)]) == 0
    assert store.verify(bad) == []
    for name in ("shard-00001.npy", "shard-00002.npy"):
        assert (bad / "images" / name).read_bytes() == (small / "images" / name).read_bytes()


def test_merge_refuses_a_missing_shard_file(small, tmp_path, capsys):
    bad = _copy(small, tmp_path / "bad")
    (bad / "manifest.json").unlink()
    (bad / "images" / "shard-00003.npy").unlink()
    assert main(["merge", str(bad)]) == 2
    assert "1 shard file(s) are missing: images/shard-00003.npy" in capsys.readouterr().err
    assert not (bad / "manifest.json").exists()


def test_an_altered_shard_is_refused_before_training(small, tmp_path):
    """Training keys features by the manifest's checksums: the bytes are checked against them first."""
    from jaxpose import learn

    bad = _copy(small, tmp_path / "bad")
    shard = bad / "images" / "shard-00002.npy"
    data = bytearray(shard.read_bytes())
    data[-11] ^= 0x01
    shard.write_bytes(bytes(data))
    ds = store.Dataset(bad)  # opening checks sizes only, cheaply
    with pytest.raises(store.StoreError, match="shard-00002.npy: checksum differs from the manifest"):
        learn.cached_features(ds, learn.make_trunk("pixels"), progress=False)
    assert main(["export-speed", str(bad), str(tmp_path / "speed")]) == 2


def test_a_later_writer_leaves_a_live_writers_temporary_alone(small, tmp_path):
    import socket

    from jaxpose._files import remove_dead_temporaries

    host = socket.gethostname().replace("-", "_")
    live = tmp_path / f".shard-00000.npy.tmp-{host}-{os.getpid()}"
    dead_pid = 2**22 + 12345  # above the default pid_max: no such process
    dead = tmp_path / f".shard-00001.npy.tmp-{host}-{dead_pid}"
    foreign = tmp_path / f".shard-00002.npy.tmp-otherhost-{dead_pid}"
    for f in (live, dead, foreign):
        f.write_bytes(b"partial")
    assert remove_dead_temporaries(tmp_path) == [dead]
    assert live.exists() and foreign.exists() and not dead.exists()


def test_labels_from_another_label_grid_are_refused_and_nothing_is_changed(small, tmp_path):
    """A set labelled on a turned grid (before the grids were pinned, levels 6 and 18 came out turned on some
    machines) is refused where its labels are read, with a message that says what to do; its files are untouched.
    The set's own labels are Algorithm 1's on the pinned grid, by brute force."""
    import jax

    from jaxpose.pose.posegrid import PoseGrid, assign_labels

    good = store.Dataset(small)
    assert store.labels_fit_grid(good.poses, "6") == (0, min(64, len(good)))
    turned = PoseGrid((3.0,), 6, 1, seed=1)  # another seed: the octahedron in another orientation
    bad = _copy(small, tmp_path / "turned")
    table = np.load(bad / "poses.npy")
    with jax.enable_x64(True):
        table["label_6"] = np.asarray(assign_labels(table["q"], np.linalg.norm(table["t"], axis=1), turned))
    np.save(bad / "poses.npy", table)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["poses"]["sha256"] = store.sha256_file(bad / "poses.npy")
    _rewrite(bad, manifest)
    before = _files(bad)
    wrong, checked = store.labels_fit_grid(table, "6")
    assert checked == min(64, len(table)) and wrong > checked // 2
    with pytest.raises(store.StoreError, match=r"level-6 labels are not on this jaxpose's label grid .*synth"):
        store.Dataset(bad).labels("6")
    assert _files(bad) == before


@pytest.mark.parametrize("what", ["shard", "poses", "manifest"])
def test_a_named_pipe_in_a_dataset_is_refused_not_waited_on(small, tmp_path, what):
    """A shard, the pose table or the manifest replaced by a named pipe (opening the dataset blocked forever):
    refused at once, naming the file."""
    import os

    bad = _copy(small, tmp_path / "bad")
    target = {
        "shard": bad / "images" / "shard-00000.npy",
        "poses": bad / "poses.npy",
        "manifest": bad / "manifest.json",
    }[what]
    target.unlink()
    os.mkfifo(target)
    with pytest.raises(store.StoreError, match=rf"{target.name}: is a named pipe|{target.name} is a named pipe"):
        store.Dataset(bad).images([0])


def test_an_edited_manifest_is_caught_by_its_digest(small, tmp_path):
    bad = _copy(small, tmp_path / "bad")
    manifest = json.loads((bad / "manifest.json").read_text())
    assert manifest["digest"] == store.manifest_digest(manifest)  # the writer's
    manifest["splits"]["train"], manifest["splits"]["test"] = manifest["splits"]["test"], manifest["splits"]["train"]
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(store.StoreError, match="digest does not match its content"):
        store.Dataset(bad)
    assert any("digest does not match" in p for p in store.verify(bad))


def test_consistent_looking_shard_entries_that_pair_images_with_other_poses_are_refused(small, tmp_path):
    """Swapped entries (each with its own file's checksum), a shard file listed twice, and starts or counts that
    disagree with shard_size all look consistent to checksums; the layout check names each (digests made to
    match, as a careful forger would)."""
    manifest = json.loads((small / "manifest.json").read_text())
    assert len(manifest["shards"]) >= 2
    edits = {
        "swapped": lambda m: m["shards"].__setitem__(slice(0, 2), [m["shards"][1], m["shards"][0]]),
        "files swapped": lambda m: [
            m["shards"][0].update(file=m["shards"][1]["file"], sha256=m["shards"][1]["sha256"]),
        ],
        "start": lambda m: m["shards"][1].update(start=m["shards"][1]["start"] + 1),
        "shard size": lambda m: m.update(shard_size=m["shard_size"] + 1),
        "dropped": lambda m: m["shards"].pop(),
    }
    for name, edit in edits.items():
        bad = _copy(small, tmp_path / name.replace(" ", "-"))
        m = json.loads((bad / "manifest.json").read_text())
        edit(m)
        _rewrite(bad, m)
        with pytest.raises(store.StoreError, match="shard"):
            store.Dataset(bad)
        assert store.verify(bad), name


def test_a_fortran_ordered_shard_of_the_right_size_is_refused(small, tmp_path):
    bad = _copy(small, tmp_path / "bad")
    shard = bad / "images" / "shard-00000.npy"
    images = np.load(shard)
    np.save(shard, np.asfortranarray(images))
    assert shard.stat().st_size == (small / "images" / "shard-00000.npy").stat().st_size  # same byte count
    with pytest.raises(store.StoreError, match="Fortran-ordered"):
        store.Dataset(bad)
    assert any("Fortran-ordered" in p for p in store.verify(bad))


def test_pose_table_ids_must_be_the_row_numbers_and_images_refuse_ids_out_of_range(small, tmp_path):
    ds = store.Dataset(small)
    with pytest.raises(store.StoreError, match="no image -1"):
        ds.images([-1])
    with pytest.raises(store.StoreError, match=f"no image {len(ds)}"):
        ds.images([0, len(ds)])
    with pytest.raises(store.StoreError, match="ids must be integers"):
        ds.images(np.array([0.5]))
    assert ds.images([]).shape == (0, *ds.image_shape)
    bad = _copy(small, tmp_path / "bad")
    table = np.load(bad / "poses.npy")
    table["id"][[0, 1]] = table["id"][[1, 0]]
    np.save(bad / "poses.npy", table)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["poses"]["sha256"] = store.sha256_file(bad / "poses.npy")
    _rewrite(bad, manifest)
    with pytest.raises(store.StoreError, match="record 0 has id 1"):
        store.Dataset(bad)
    assert any("record 0 has id 1" in p for p in store.verify(bad))
