"""experiments/learning_curve.py: net6's protocol on more renders, the overlap guard, the table and the figure."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from jaxpose import datasets
from jaxpose.datasets import store

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("learning_curve", ROOT / "experiments" / "learning_curve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("curve")
    out = []
    for seed in (0, 1):
        path = root / f"clean-18-seed{seed}"
        datasets.synthesize("clean-18", path, scale=0.02, seed=seed, shard_size=64, processes=1, progress=False)
        out.append(store.Dataset(path))
    return out


def test_shared_poses_finds_a_set_in_itself_and_none_in_another_seed(sets):
    lc, (base, other) = _script(), sets
    assert lc.shared_poses(base, base) == len(base.split_ids("train"))
    assert lc.shared_poses(base, other) == 0
    # the same count by brute force: a training pose of `other` equal to any pose of `base`
    q, t = other.poses["q"][other.split_ids("train")], other.poses["t"][other.split_ids("train")]
    same = (np.abs(np.abs(q @ base.poses["q"].T) - 1) < 1e-12) & (
        np.linalg.norm(t[:, None] - base.poses["t"][None], axis=-1) < 1e-9
    )
    assert int(same.any(axis=1).sum()) == 0


def test_learning_curve_trains_tests_and_draws(sets, tmp_path, capsys):
    lc, (base, other) = _script(), sets
    out = tmp_path / "curve"
    lc.main([str(base.path), str(other.path), "--extra", "0", "20", "--trunk", "pixels", "--out", str(out)])
    data = json.loads((out / "learning_curve.json").read_text())
    rows = data["rows"]
    n_base = len(base.split_ids("train"))
    assert [r["train_images"] for r in rows] == [n_base, n_base + 20]
    for r in rows:
        assert r["test_images"] == len(base.split_ids("test"))  # always the base set's own test split
        assert r["test_errors"] == round((1 - r["test_accuracy"]) * r["test_images"])
        assert 0 <= r["val_accuracy"] <= 1
    assert (out / "learning_curve.png").stat().st_size > 0
    assert "pixels" in (out / "learning_curve.md").read_text()
    assert "wrote" in capsys.readouterr().out


def test_learning_curve_refuses_an_extra_set_with_the_base_poses(sets, tmp_path):
    lc, (base, _) = _script(), sets
    with pytest.raises(SystemExit, match="render the extra set with another seed"):
        lc.main([str(base.path), str(base.path), "--extra", "0", "--trunk", "pixels", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--extra counts must lie in 0.."):
        lc.main([str(base.path), str(sets[1].path), "--extra", "100000", "--trunk", "pixels", "--out", str(tmp_path)])


def test_nearest_training_pose_matches_scipy(sets):
    from scipy.spatial.transform import Rotation

    lc, (base, other) = _script(), sets
    got = lc.nearest_training_deg(base, other, 20)
    train = [(base, base.split_ids("train")[: lc.NET6_TRAIN]), (other, other.split_ids("train")[:20])]
    q = np.concatenate([d.poses["q"][i] for d, i in train])
    r = np.concatenate([np.linalg.norm(d.poses["t"][i], axis=1) for d, i in train])
    rot = Rotation.from_quat(q[:, [1, 2, 3, 0]])  # jaxpose's (w, x, y, z) as scipy's (x, y, z, w)
    for j, i in enumerate(base.split_ids("test")):
        same = np.abs(r - np.linalg.norm(base.poses["t"][i])) < 1e-6
        mine = Rotation.from_quat(base.poses["q"][i][[1, 2, 3, 0]])
        want = np.degrees((rot[same] * mine.inv()).magnitude()).min()
        assert got[j] == pytest.approx(want, abs=1e-5)
    assert np.all(got > 0)  # another seed's poses: none is a test pose
