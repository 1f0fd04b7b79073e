"""Boresight-roll augmentation: poses against scipy's Rotation, pixels against the pinhole projection and the
renderer, labels against a brute-force nearest label, and the dataset it writes."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose import datasets
from jaxpose.cli import main as cli_main
from jaxpose.datasets import augment, store
from jaxpose.pose.camera import PAPER_CAMERA, Camera, project
from jaxpose.pose.posegrid import PoseGrid


def _wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def _rot(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


def test_roll_poses_turn_the_camera_frame_about_its_z_axis():
    rng = np.random.default_rng(3)
    q = _wxyz(Rotation.random(50, random_state=4))
    t = rng.normal(size=(50, 3)) + [0, 0, 8]
    phi = rng.uniform(-np.pi, np.pi, 50)
    q2, t2 = augment.roll_poses(q, t, phi)
    roll = Rotation.from_rotvec(np.outer(phi, [0, 0, 1]))
    np.testing.assert_allclose((_rot(q2) * (roll * _rot(q)).inv()).magnitude(), 0, atol=1e-9)
    np.testing.assert_allclose(t2, roll.apply(t), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t2, axis=1), np.linalg.norm(t, axis=1))  # the range stays


@pytest.mark.parametrize("camera", [PAPER_CAMERA, Camera(width=160, height=120, fx=300.0, fy=240.0, cx=70.5, cy=64.0)])
def test_a_rolled_image_puts_a_point_where_the_rolled_pose_projects_it(camera):
    """A bright square drawn at a body point's projection lands, after the roll, at the rolled pose's projection
    of the same point (square and non-square pixels, principal point off the image centre)."""
    rng = np.random.default_rng(0)
    q, t = _wxyz(Rotation.random(random_state=1)), np.array([0.1, -0.05, 6.0])
    point = np.array([[0.2, 0.1, -0.15]])
    for phi in rng.uniform(-np.pi, np.pi, 4):
        u, v = np.asarray(project(camera, point, q, t))[0]
        img = np.zeros((1, camera.height, camera.width), np.uint8)
        iu, iv = int(round(u)), int(round(v))
        img[0, iv - 2 : iv + 3, iu - 2 : iu + 3] = 200
        rolled = augment.roll_images(img, np.array([phi]), camera)[0].astype(float)
        q2, t2 = augment.roll_poses(q[None], t[None], np.array([phi]))
        u2, v2 = np.asarray(project(camera, point, q2[0], t2[0]))[0]
        vv, uu = np.mgrid[0 : camera.height, 0 : camera.width]
        centroid = np.array([(uu * rolled).sum(), (vv * rolled).sum()]) / rolled.sum()
        # the square was drawn at the rounded projection: the centroid moves by the rounding, mapped by the roll
        shift = augment.pixel_map(phi, camera.fx, camera.fy) @ np.array([iu - u, iv - v])
        np.testing.assert_allclose(centroid, np.array([u2, v2]) + shift, atol=0.05)


def test_a_rolled_render_matches_the_render_of_the_rolled_pose():
    from jaxpose.render import Renderer, scene

    renderer = Renderer(scene.tango(), PAPER_CAMERA)
    q = _wxyz(Rotation.random(3, random_state=5))
    t = np.array([[0.0, 0.0, 5.0], [0.3, -0.2, 6.0], [-0.4, 0.3, 8.0]])
    phi = np.array([0.6, -1.3, 2.5])
    q2, t2 = augment.roll_poses(q, t, phi)
    truth = renderer.render(q2, t2).astype(float)
    rolled = augment.roll_images(renderer.render(q, t), phi, PAPER_CAMERA).astype(float)
    wrong = augment.roll_images(renderer.render(q, t), -phi, PAPER_CAMERA).astype(float)
    for k in range(3):
        error, wrong_error = np.abs(rolled[k] - truth[k]).mean(), np.abs(wrong[k] - truth[k]).mean()
        assert error < 0.15 * wrong_error, (k, error, wrong_error)
        lit, lit_truth = rolled[k] > 10, truth[k] > 10
        assert (lit & lit_truth).sum() / (lit | lit_truth).sum() > 0.9  # silhouettes agree but for edge pixels


def test_roll_angles_spread_the_copies_evenly():
    phi = augment.roll_angles(100, 5, seed=2)
    steps = np.diff(np.concatenate([np.zeros((100, 1)), phi, np.full((100, 1), 2 * np.pi)], axis=1) % (2 * np.pi))
    assert phi.shape == (100, 5)
    np.testing.assert_allclose(steps[:, 1:-1], 2 * np.pi / 6)  # copies 2 pi / (copies + 1) apart
    assert np.all((phi > 0) & (phi < 2 * np.pi))  # never the original's own roll
    assert not np.allclose(phi, augment.roll_angles(100, 5, seed=3))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    path = tmp_path_factory.mktemp("roll") / "clean-18"
    datasets.synthesize("clean-18", path, scale=0.01, shard_size=32, processes=1, progress=False)
    return store.Dataset(path)


def test_roll_augment_writes_rolled_training_images_with_their_labels(clean, tmp_path):
    out = tmp_path / "rolled"
    augment.roll_augment(clean.path, out, copies=3, first=10, seed=1, shard_size=8, progress=False)
    ds = store.Dataset(out).check()
    assert store.verify(out) == []
    source_ids = clean.split_ids("train")[:10]
    assert len(ds) == 30 and set(ds.poses["split"]) == {"train"}  # training images only: no val or test pose leaks
    phi = augment.roll_angles(10, 3, seed=1).ravel()
    which = np.repeat(source_ids, 3)
    roll = Rotation.from_rotvec(np.outer(phi, [0, 0, 1]))
    angle = (_rot(ds.poses["q"]) * (roll * _rot(clean.poses["q"][which])).inv()).magnitude()
    np.testing.assert_allclose(angle, 0, atol=1e-9)
    np.testing.assert_allclose(ds.poses["t"], roll.apply(clean.poses["t"][which]), atol=1e-12)
    # level 18: the nearest of the grid's attitudes (scipy's angle, brute force) at the nearest range
    grid = PoseGrid.preset("18").labels()
    want = []
    for q, r in zip(ds.poses["q"], ds.poses["range"], strict=True):
        ang = (_rot(grid.q).inv() * _rot(q)).magnitude()
        near_range = np.abs(np.linalg.norm(grid.t, axis=1) - r)
        ang = ang + 1e6 * (near_range > near_range.min() + 1e-9)
        want.append(int(np.argmin(ang)))
    np.testing.assert_array_equal(ds.labels("18"), want)
    camera = Camera(**ds.manifest["params"]["camera"])
    np.testing.assert_array_equal(ds.images(np.arange(30)), augment.roll_images(clean.images(which), phi, camera))
    roll_info = ds.manifest["params"]["roll"]
    assert roll_info["copies"] == 3 and roll_info["first"] == 10 and roll_info["source_recipe"] == "clean-18"
    assert ds.manifest["params"]["camera"] == clean.manifest["params"]["camera"]  # refine and eval read it
    # a second call finds the finished folder and leaves it as it is
    before = (out / "manifest.json").read_bytes()
    augment.roll_augment(clean.path, out, copies=3, first=10, seed=1, shard_size=8, progress=False)
    assert (out / "manifest.json").read_bytes() == before


def test_roll_augment_refusals(clean, tmp_path):
    n = len(clean.split_ids("train"))
    with pytest.raises(ValueError, match="copies"):
        augment.roll_augment(clean.path, tmp_path / "a", copies=0)
    with pytest.raises(ValueError, match=f"1..{n}"):
        augment.roll_augment(clean.path, tmp_path / "b", first=n + 1)
    noisy = tmp_path / "gaussian-1"
    datasets.synthesize("gaussian-1", noisy, scale=0.005, processes=1, progress=False)
    with pytest.raises(ValueError, match="sensor noise"):
        augment.roll_augment(noisy, tmp_path / "c")
    with pytest.raises(store.StoreError):
        augment.roll_augment(tmp_path / "missing", tmp_path / "d")
    # another request into a finished folder is refused, not mixed in
    augment.roll_augment(clean.path, tmp_path / "e", copies=1, first=4, progress=False)
    with pytest.raises(store.StoreError, match="another dataset"):
        augment.roll_augment(clean.path, tmp_path / "e", copies=2, first=4, progress=False)


def test_an_imported_speed_set_rolls_with_its_camera_json(clean, tmp_path):
    """A SPEED-layout set (its intrinsics in camera.json, read into the import's params.camera) rolls exactly as
    the set it came from."""
    from jaxpose.datasets import speed

    speed.export_speed(clean.path, tmp_path / "speed")
    imported = store.Dataset(speed.import_speed(tmp_path / "speed", tmp_path / "imported", levels=("18",)))
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        assert imported.manifest["params"]["camera"][key] == pytest.approx(clean.manifest["params"]["camera"][key])
    a = store.Dataset(augment.roll_augment(clean.path, tmp_path / "a", copies=2, first=6, progress=False))
    b = store.Dataset(augment.roll_augment(imported.path, tmp_path / "b", copies=2, first=6, progress=False))
    # the import keeps the images and poses; its train split holds the same images in the same order
    np.testing.assert_array_equal(
        imported.images(imported.split_ids("train")[:6]), clean.images(clean.split_ids("train")[:6])
    )
    np.testing.assert_array_equal(b.images(np.arange(12)), a.images(np.arange(12)))
    np.testing.assert_allclose(b.poses["q"], a.poses["q"], atol=1e-6)
    np.testing.assert_array_equal(b.labels("18"), a.labels("18"))


def test_a_set_lit_from_the_camera_frame_is_refused(tmp_path):
    from jaxpose.render import Lighting

    path = tmp_path / "camera-lit"
    lighting = Lighting(frame="camera")
    datasets.synthesize("clean", path, scale=0.005, lighting=lighting, processes=1, progress=False)
    with pytest.raises(ValueError, match="lit from the 'camera' frame"):
        augment.roll_augment(path, tmp_path / "rolled")


def test_cli_augment_roll(clean, tmp_path, capsys):
    assert cli_main(["augment-roll", str(clean.path), str(tmp_path / "r"), "--copies", "2", "--first", "5"]) == 0
    assert "10 rolled training images" in capsys.readouterr().out
    assert json.loads((tmp_path / "r" / "manifest.json").read_text())["count"] == 10
    with pytest.raises(SystemExit):
        cli_main(["augment-roll", str(clean.path), str(tmp_path / "s"), "--copies", "0"])
    assert "--copies" in capsys.readouterr().err


def test_roll_augment_experiment_trains_on_the_rolls_and_tests_on_the_base(clean, tmp_path, capsys):
    import importlib.util
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "experiments"))
    try:
        spec = importlib.util.spec_from_file_location("roll_augment", root / "experiments" / "roll_augment.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(root / "experiments"))
    out = tmp_path / "exp"
    args = [str(clean.path), "--copies", "0", "2", "--trunk", "pixels", "--sets", str(tmp_path / "sets")]
    mod.main([*args, "--out", str(out)])
    rows = json.loads((out / "roll_augment.json").read_text())["rows"]
    n = len(clean.split_ids("train"))
    assert [(r["copies"], r["train_images"]) for r in rows] == [(0, n), (2, 3 * n)]
    for r in rows:
        assert r["test_images"] == len(clean.split_ids("test"))  # the base set's own test split, always
        assert r["test_errors"] == round((1 - r["test_accuracy"]) * r["test_images"])
    # the rolls add attitudes about the boresight: a test pose's nearest training pose is no farther
    assert rows[1]["nearest_training_deg_median"] <= rows[0]["nearest_training_deg_median"]
    rolled = store.Dataset(tmp_path / "sets" / f"{clean.path.name}-roll2-first{n}-seed0").check()
    assert len(rolled) == 2 * n and rolled.manifest["params"]["roll"]["copies"] == 2
    assert "wrote" in capsys.readouterr().out
