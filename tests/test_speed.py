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


def _exported(tmp_path):
    """A small clean set exported in SPEED's layout: its folder and its camera.json."""
    src = tmp_path / "clean"
    assert main(["synth", "clean", "--scale", "0.02", "--shard-size", "10", "--processes", "1", "--out", str(src)]) == 0
    out = tmp_path / "speed"
    assert main(["export-speed", str(src), str(out)]) == 0
    return out, json.loads((out / "camera.json").read_text())


def test_import_checks_camera_json_and_numbers_beyond_a_float(tmp_path):
    """camera.json is the intrinsics every later step uses: a negative focal length, a zero size, a string field,
    a size that is not the images', a matrix that disagrees with its own fields or a distortion of the wrong
    length are refused naming the field; a 400-digit integer in a quaternion is a named error, not an
    OverflowError traceback; lens distortion is kept but refused where a pinhole camera would use it."""
    out, good = _exported(tmp_path)
    w, h = good["Nu"], good["Nv"]
    for field, value, message in (
        ("fx", -3000.0, "'fx' must be a positive number of pixels, got -3000.0"),
        ("Nu", 0, "'Nu' must be a positive number of pixels, got 0"),
        ("fy", "3003", "'fy' must be a positive number of pixels, got '3003'"),
        ("ccx", None, "'ccx' must be a finite number of pixels"),
        ("Nv", h + 1, rf"says the images are {w} x {h + 1} pixels \(Nu x Nv\), they are {w} x {h}"),
        ("cameraMatrix", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "'cameraMatrix' .* disagrees with fx, fy, ccx, ccy"),
        ("cameraMatrix", [[1, 0], [0, 1]], "'cameraMatrix' must be 3 x 3 finite numbers"),
        ("distCoeffs", [0.1, 0.2, 0.3], "'distCoeffs' must be 4, 5, 8, 12 or 14 finite numbers"),
        ("fx", 10**400, "'fx' must be a positive number of pixels"),
    ):
        (out / "camera.json").write_text(json.dumps(dict(good, **{field: value})))
        with pytest.raises(store.StoreError, match=rf"camera.json: {message}"):
            speed.import_speed(out, tmp_path / "imported")
    (out / "camera.json").write_text(json.dumps(dict(good, distCoeffs=[-0.2, 0.05, 0, 0, 0])))
    distorted = store.Dataset(speed.import_speed(out, tmp_path / "distorted", levels=("6",)))
    with pytest.raises(store.StoreError, match=r"lens distortion \(distCoeffs \[-0.2, 0.05, 0, 0, 0\]\)"):
        distorted.camera()
    (out / "camera.json").write_text(json.dumps(good))
    records = json.loads((out / "test.json").read_text())
    text = json.dumps(records).replace(json.dumps(records[1]["q_vbs2tango"]), "[1" + "0" * 400 + ", 0, 0, 0]", 1)
    (out / "test.json").write_text(text)
    with pytest.raises(store.StoreError, match=r"test.json: record 1 .*must be lists of numbers that fit a float"):
        speed.import_speed(out, tmp_path / "imported")
    (out / "test.json").write_text("[" + "1" * 5000 + "]")
    with pytest.raises(store.StoreError, match=r"test.json: not valid JSON \(Exceeds the limit"):
        speed.import_speed(out, tmp_path / "imported")
    (out / "test.json").write_text(json.dumps(records))
    back = store.Dataset(speed.import_speed(out, tmp_path / "imported", levels=("6",)))
    assert back.camera().fx == good["fx"] and (back.camera().width, back.camera().height) == (w, h)


def test_speed_focal_lengths_in_metres_are_read_through_the_pixel_pitch(tmp_path):
    """SPEED's camera.json gives fx, fy in metres beside the pixel pitch ppx, ppy (SPEED+: 0.0176 m, 5.86 um,
    and a calibrated cameraMatrix 0.5 % from their ratio). The imported camera is the file's matrix in pixels: it
    projects body points where OpenCV's projectPoints puts them with that matrix; without a matrix it is
    fx / ppx. A focal length in metres with no pitch, or a matrix in other units, is refused naming the field."""
    import cv2

    out, mine = _exported(tmp_path)
    w, h = mine["Nu"], mine["Nv"]
    fx_px = mine["fx"] * 1.004  # a calibrated focal length near the nominal one, as SPEED+'s is
    k = [[fx_px, 0, w / 2], [0, fx_px * 0.999, h / 2], [0, 0, 1]]
    metres = {"Nu": w, "Nv": h, "ppx": 5.86e-6, "ppy": 5.86e-6, "fx": mine["fx"] * 5.86e-6, "fy": mine["fy"] * 5.86e-6}
    metres |= {"ccx": w / 2, "ccy": h / 2, "cameraMatrix": k, "distCoeffs": [0.0] * 5}
    (out / "camera.json").write_text(json.dumps(metres))
    cam = store.Dataset(speed.import_speed(out, tmp_path / "metres", levels=("6",))).camera()
    np.testing.assert_allclose(cam.K, k)
    points = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    q, t = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]), np.array([0.2, -0.1, 8.0])
    rvec = Rotation.from_quat(np.roll(q, -1)).as_rotvec()
    want, _ = cv2.projectPoints(points, rvec, t, np.array(k), np.zeros(5))
    np.testing.assert_allclose(np.asarray(project(cam, points, q, t)), want[:, 0], rtol=1e-9)
    no_matrix = {key: v for key, v in metres.items() if key != "cameraMatrix"}
    (out / "camera.json").write_text(json.dumps(no_matrix))
    cam = store.Dataset(speed.import_speed(out, tmp_path / "pitch", levels=("6",))).camera()
    assert cam.fx == pytest.approx(mine["fx"]) and cam.fy == pytest.approx(mine["fy"])
    for bad, message in (
        ({key: v for key, v in metres.items() if key not in ("ppx", "ppy")}, r"a focal length in metres needs ppx"),
        (
            dict(metres, cameraMatrix=[[fx_px * 1e-3, 0, w / 2], [0, fx_px, h / 2], [0, 0, 1]]),
            r"disagrees with fx / ppx",
        ),
        (dict(metres, ppx=0), r"'ppx' must be a positive number of metres per pixel, got 0"),
        (dict(metres, cameraMatrix=[[fx_px, 1, w / 2], [0, fx_px, h / 2], [0, 0, 1]]), r"no skew"),
    ):
        (out / "camera.json").write_text(json.dumps(bad))
        with pytest.raises(store.StoreError, match=rf"camera.json: .*{message}"):
            speed.import_speed(out, tmp_path / "imported")
