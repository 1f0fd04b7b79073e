"""SPEED layout: the quaternion convention checked with SPEED's own projection, and the export/import round trip."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.cli import main
from jaxpose.datasets import speed, store
from jaxpose.pose import so3
from jaxpose.pose.camera import PAPER_CAMERA, project
from jaxpose.render import scene


def _speed_project(q, r, points, k):
    """SPEED's utils.project, transcribed: x_cam = quat2dcm(q)^T p + r, then the intrinsic matrix."""
    pose = np.hstack((np.transpose(speed.quat2dcm(q)), np.expand_dims(r, 1)))
    p_cam = pose @ np.vstack([points.T, np.ones(len(points))])
    p_cam = p_cam / p_cam[2]
    uv = np.asarray(k) @ p_cam
    return uv[:2].T


def test_speed_projection_equals_ours():
    k = PAPER_CAMERA.K
    kp = scene.tango_keypoints()
    for seed in range(5):
        q = np.asarray(so3.from_xyzw(Rotation.random(random_state=seed).as_quat()))
        t = np.array([0.1 * seed, -0.2, 6.0])
        np.testing.assert_allclose(_speed_project(q, t, kp, k), np.asarray(project(PAPER_CAMERA, kp, q, t)), atol=1e-9)


def test_export_and_import_round_trip(tmp_path):
    src = tmp_path / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(src)]) == 0
    out = tmp_path / "speed"
    assert main(["export-speed", str(src), str(out)]) == 0
    ds = store.Dataset(src)
    records = json.loads((out / "test.json").read_text())
    assert len(records) == ds.manifest["splits"]["test"]
    cam = json.loads((out / "camera.json").read_text())
    kp = scene.tango_keypoints()
    for rec in records[:3]:
        i = int(rec["filename"][3:9])
        row = ds.poses[i]
        ours = np.asarray(project(PAPER_CAMERA, kp, row["q"], row["t"]))
        q, r = np.array(rec["q_vbs2tango"]), np.array(rec["r_Vo2To_vbs_true"])
        theirs = _speed_project(q, r, kp, cam["cameraMatrix"])
        np.testing.assert_allclose(theirs, ours, atol=1e-9)
    back = tmp_path / "back"
    assert main(["import-speed", str(out), str(back), "--levels", "6"]) == 0
    imported = store.Dataset(back)
    assert store.verify(back) == []
    assert len(imported) == len(ds)
    for split in store.SPLITS:
        ids_in = imported.split_ids(split)
        names = [int(json.loads((out / f"{split}.json").read_text())[k]["filename"][3:9]) for k in range(len(ids_in))]
        np.testing.assert_array_equal(imported.images(ids_in), ds.images(np.array(names)))
        np.testing.assert_allclose(imported.poses["q"][ids_in], ds.poses["q"][names])
        np.testing.assert_array_equal(imported.poses["label_6"][ids_in], ds.poses["label_6"][names])


def test_import_refuses_image_names_that_leave_the_folder(tmp_path, capsys):
    src = tmp_path / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(src)]) == 0
    out = tmp_path / "speed"
    assert main(["export-speed", str(src), str(out)]) == 0
    secret = tmp_path / "secret.png"
    secret.write_bytes(
        (out / "images" / "test" / json.loads((out / "test.json").read_text())[0]["filename"]).read_bytes()
    )
    for name in ("../../secret.png", str(secret)):
        records = json.loads((out / "test.json").read_text())
        records[0]["filename"] = name
        (out / "test.json").write_text(json.dumps(records))
        assert main(["import-speed", str(out), str(tmp_path / "imported")]) == 2
        err = capsys.readouterr().err
        (line,) = [ln for ln in err.splitlines() if "error" in ln]
        assert line.startswith("jaxpose import-speed: error: ") and "test.json: image filename" in line
        assert "leaves" in line and "Traceback" not in err


def test_import_names_bad_records_and_unreadable_images(tmp_path):
    src = tmp_path / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(src)]) == 0
    out = tmp_path / "speed"
    assert main(["export-speed", str(src), str(out)]) == 0
    good = json.loads((out / "test.json").read_text())
    for field, value, message in (
        ("q_vbs2tango", [float("nan"), 0, 0, 1], "is not a finite unit quaternion"),
        ("q_vbs2tango", [0, 0, 0, 0], "is not a finite unit quaternion"),
        ("q_vbs2tango", [0.5, 0.5, 0.5, 0.6], "is not a finite unit quaternion"),
        ("r_Vo2To_vbs_true", [0, 0, -3], "is not a finite position in front of the camera"),
        ("r_Vo2To_vbs_true", "far", "must be lists of numbers"),
    ):
        records = [dict(r) for r in good]
        records[2][field] = value
        (out / "test.json").write_text(json.dumps(records))
        with pytest.raises(store.StoreError, match=rf"test.json: record 2 \('{good[2]['filename']}'\): .*{message}"):
            speed.import_speed(out, tmp_path / "imported")
    (out / "test.json").write_text(json.dumps(good))
    png = out / "images" / "test" / good[0]["filename"]
    png.write_bytes(png.read_bytes()[:60])  # truncated
    with pytest.raises(store.StoreError, match=rf"{good[0]['filename']}: not a readable image"):
        speed.import_speed(out, tmp_path / "imported")
    (out / "test.json").write_text("[{")
    with pytest.raises(store.StoreError, match=r"test.json: not valid JSON \(line 1 column 3"):
        speed.import_speed(out, tmp_path / "imported")


def test_import_refuses_pipes_bombs_and_deep_json_naming_the_file(tmp_path):
    """A named pipe where an image should be (it blocked forever), a 225-megapixel PNG of a few hundred bytes (a
    PIL traceback) and a deeply nested JSON file (a recursion message naming no file): each a StoreError naming
    the file, in seconds."""
    import os

    from PIL import Image

    src = tmp_path / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(src)]) == 0
    out = tmp_path / "speed"
    assert main(["export-speed", str(src), str(out)]) == 0
    good = json.loads((out / "test.json").read_text())
    png = out / "images" / "test" / good[0]["filename"]
    saved = png.read_bytes()
    png.unlink()
    os.mkfifo(png)
    with pytest.raises(store.StoreError, match=rf"{good[0]['filename']} is a named pipe, not a regular file"):
        speed.import_speed(out, tmp_path / "imported")
    png.unlink()
    Image.new("1", (15000, 15000)).save(png)  # 225 megapixels in a small file
    assert png.stat().st_size < 100_000
    with pytest.raises(store.StoreError, match=rf"{good[0]['filename']}: claims (15000 x 15000|more) pixels"):
        speed.import_speed(out, tmp_path / "imported")
    png.write_bytes(saved)
    (out / "test.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(store.StoreError, match=r"test.json: JSON nested too deeply"):
        speed.import_speed(out, tmp_path / "imported")
