"""Recipes, splits, labels, noise and offsets of the paper's datasets, and the flight-like stand-in."""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.transform import Rotation

from jaxpose import datasets
from jaxpose.datasets import store
from jaxpose.datasets.trajectory import HCWOrbit, flight_like_poses, flight_set_poses, hcw_positions
from jaxpose.pose.camera import PAPER_CAMERA
from jaxpose.pose.posegrid import PoseGrid
from jaxpose.render import sensor

PAPER_COUNTS = {
    "clean": 1601,
    "clean-18": 4803,
    "clean-648": 40968,
    "clean-3k": 125000,
    "gaussian-1": 1601,
    "gaussian-5": 1601,
    "gaussian-10": 1601,
    "uncentered-1": 1601,
    "uncentered-2": 1601,
    "uncentered-3": 1601,
    "imitation-25": 25,
}
#: jaxpose's own sets, beyond the paper's ten and imitation-25.
OWN_COUNTS = {"flight-1k": 1000, "flight-train": 50000}
#: the domain-shift suite: flight-1k's poses under one change each
SHIFT_COUNTS = {f"flight-1k-{c}": 1000 for c in ("sun", "earth", "materials", "camera", "pyrender", "randomised")}


def test_paper_scale_image_counts():
    assert {k: r.image_count() for k, r in datasets.RECIPES.items()} == {**PAPER_COUNTS, **OWN_COUNTS, **SHIFT_COUNTS}
    assert datasets.get_recipe("Centered-2") == datasets.RECIPES["uncentered-2"]


def _nearest_label_brute_force(q, r, grid):
    """Algorithm 1 with scipy: the label at the nearest range with the smallest rotation angle."""
    lab = grid.labels()
    radii = np.asarray(grid.radii)
    rng = radii[np.argmin(np.abs(radii[None] - np.asarray(r)[:, None]), axis=1)]
    rot_img = Rotation.from_quat(np.asarray(q)[:, [1, 2, 3, 0]])
    rot_lab = Rotation.from_quat(lab.q[:, [1, 2, 3, 0]])
    out = []
    for k in range(len(q)):
        ang = (rot_lab * rot_img[k].inv()).magnitude()
        ang[lab.radius != rng[k]] = np.inf
        out.append(int(np.argmin(ang)))
    return np.array(out)


@pytest.mark.parametrize("name", list(datasets.RECIPES))
def test_recipe_poses_splits_and_labels(name):
    recipe = datasets.RECIPES[name]
    if recipe.training:  # a trajectory set ignores the scale: fewer of its rendezvous, the same recipe
        recipe = datasets.get_recipe(recipe, trajectory=1000, trajectories=50)
    scale = 0.01 if name in ("clean-648", "clean-3k") else 0.05
    poses = datasets.recipe_poses(recipe, scale=scale, seed=0)
    n = recipe.image_count(scale)
    assert len(poses["q"]) == len(poses["t"]) == len(poses["split"]) == n
    counts = {s: int((poses["split"] == s).sum()) for s in store.SPLITS}
    assert sum(counts.values()) == n  # each image in exactly one split
    assert abs(counts["train"] - 0.6 * n) <= 1 and abs(counts["val"] - 0.2 * n) <= 1
    assert set(poses["labels"]) == set(recipe.levels)
    sample = np.arange(0, n, max(1, n // 40))
    for level, labels in poses["labels"].items():
        grid = PoseGrid.preset(level)
        assert labels.min() >= 0 and labels.max() < grid.num_labels
        r = np.linalg.norm(poses["t"][sample], axis=1)
        np.testing.assert_array_equal(labels[sample], _nearest_label_brute_force(poses["q"][sample], r, grid))
    if recipe.offset != (0.0, 0.0, 0.0):
        np.testing.assert_allclose(poses["t"][0], np.array([0, 0, 3.0]) + recipe.offset)


def test_derived_sets_share_poses_and_splits_with_clean():
    clean = datasets.recipe_poses(datasets.RECIPES["clean"], 0.05)
    for name in ("gaussian-5", "uncentered-3"):
        other = datasets.recipe_poses(datasets.RECIPES[name], 0.05)
        np.testing.assert_array_equal(other["q"], clean["q"])
        np.testing.assert_array_equal(other["split"], clean["split"])


def test_flight_like_poses_are_off_grid_and_in_range():
    p = flight_like_poses(25, seed=0)
    r = np.linalg.norm(p["t"], axis=1)
    assert 8.0 <= r.min() and r.max() <= 11.5
    # pointed at the target, but not exactly: off-axis angles of a fraction of a degree to a few degrees
    off = np.degrees(np.arccos(p["t"][:, 2] / r))
    assert 0.05 < np.median(off) < 3 and off.max() < 6
    # not on any label grid: never the exact pose of a 3000 or 15000 label, and ranges not on the grid's
    for level in ("3000", "15000"):
        lab = PoseGrid.preset(level).labels()
        dots = np.abs(p["q"] @ lab.q.T).max(axis=1)
        assert np.all(dots < 1 - 1e-6)
    assert np.all(np.abs(r - np.round(r)) > 1e-3)
    np.testing.assert_array_equal(flight_like_poses(25, seed=0)["q"], p["q"])  # deterministic


def test_hcw_positions_solve_the_clohessy_wiltshire_equations():
    """x'' - 3 n^2 x - 2 n y' = 0, y'' + 2 n x' = 0, z'' + n^2 z = 0, by central differences, with an along-track
    offset and an out-of-phase cross-track motion (both still bounded solutions)."""
    orbit = HCWOrbit(radial_amplitude_m=4.0, cross_track_amplitude_m=3.0)
    n, h = orbit.mean_motion, 5.0
    times = np.linspace(0.0, 6000.0, 13)
    p = [hcw_positions(orbit, times + d * h, 0.7, along_offset=-3.0, cross_phase=1.1) for d in (-1, 0, 1)]
    vel, acc = (p[2] - p[0]) / (2 * h), (p[2] - 2 * p[1] + p[0]) / h**2
    x, z = p[1][:, 0], p[1][:, 2]
    scale = n * n * 4.0
    np.testing.assert_allclose(acc[:, 0] - 3 * n * n * x - 2 * n * vel[:, 1], 0.0, atol=1e-4 * scale)
    np.testing.assert_allclose(acc[:, 1] + 2 * n * vel[:, 0], 0.0, atol=1e-4 * scale)
    np.testing.assert_allclose(acc[:, 2] + n * n * z, 0.0, atol=1e-4 * scale)


def test_the_flight_set_is_off_grid_in_its_range_band_and_off_centre():
    from jaxpose.pose.camera import PAPER_CAMERA as cam

    p = flight_set_poses(1000, seed=0)
    r = np.linalg.norm(p["t"], axis=1)
    assert len(r) == 1000 and 6.0 <= r.min() and r.max() <= 14.0
    assert r.min() < 7.0 and r.max() > 13.0  # the whole band is used
    assert np.array_equal(np.bincount(p["trajectory"]), np.full(50, 20))
    # the body origin's image: up to a fifth of the 227-pixel image off centre (45 px), spread over that range
    off = np.hypot(cam.fx * p["t"][:, 0] / p["t"][:, 2], cam.fy * p["t"][:, 1] / p["t"][:, 2])
    assert off.max() < 0.2 * 227 + 1 and np.percentile(off, 90) > 30
    # rolls are free: the camera x axis direction seen in the body frame is spread round the boresight
    lab = PoseGrid.preset("3000").labels()
    assert np.all(np.abs(p["q"] @ lab.q.T).max(axis=1) < 1 - 1e-6)
    np.testing.assert_array_equal(flight_set_poses(1000, seed=0)["t"], p["t"])  # deterministic
    assert not np.array_equal(flight_set_poses(1000, seed=1)["t"], p["t"])
    with pytest.raises(ValueError, match="trajectories must be an integer in 1..count"):
        flight_set_poses(10, trajectories=11)


def test_flight_1k_recipe_and_old_manifests():
    """flight-1k spreads 1000 poses over 50 rendezvous; recipes without the new field write the manifest fields
    they always did (so datasets built before it still resume)."""
    r = datasets.get_recipe("flight-1k")
    assert r.image_count(0.01) == 1000 and r.fields()["trajectories"] == 50
    assert "trajectories" not in datasets.get_recipe("imitation-25").fields()
    assert "trajectories" not in datasets.get_recipe("clean").fields()
    poses = datasets.recipe_poses(r)
    np.testing.assert_array_equal(poses["t"], flight_set_poses(1000, seed=0)["t"])
    with pytest.raises(ValueError, match="trajectories must be an integer from 1 to the image count"):
        datasets.get_recipe("imitation-25", trajectories=26)


def test_the_flight_training_set_draws_other_rendezvous_with_the_target_centred():
    """flight-train is flight-1k's recipe on its own random stream: the same range band and free roll, the body
    origin on the boresight, and no pose of flight-1k among its poses (nor a near one: within 5 cm and 1 deg)."""
    test = flight_set_poses(1000, seed=0)
    r = datasets.get_recipe("flight-train", trajectory=2000, trajectories=100)
    assert r.fields()["training"] is True and "training" not in datasets.get_recipe("flight-1k").fields()
    train = datasets.recipe_poses(r)
    assert train["labels"].keys() == {"3000", "15000"} and sorted(set(train["split"])) == ["test", "train", "val"]
    np.testing.assert_allclose(train["t"][:, :2], 0.0, atol=1e-9)  # on the boresight: x = y = 0 in the camera
    rng_m = np.linalg.norm(train["t"], axis=1)
    assert 6.0 <= rng_m.min() < 7.0 and 13.0 < rng_m.max() <= 14.0
    # no pose of the test set: nearest translation within 5 cm whose attitude is also within 1 deg
    d = np.linalg.norm(train["t"][:, None] - test["t"][None], axis=-1)
    cos = np.abs(train["q"] @ test["q"].T)
    assert not np.any((d < 0.05) & (cos > np.cos(np.deg2rad(0.5)))), "a flight-1k pose in the training set"
    # free roll and attitudes spread over SO(3): the camera's roll about the boresight seen from the body
    roll = Rotation.from_quat(train["q"][:, [1, 2, 3, 0]]).as_euler("ZYX")[:, 0]
    assert np.histogram(roll, bins=8, range=(-np.pi, np.pi))[0].min() > 0.08 * len(roll)
    # stream 0 is flight-1k's draws, unchanged; pointing errors off gives a centred copy of other orbits
    np.testing.assert_array_equal(flight_set_poses(1000, seed=0, stream=0)["t"], test["t"])
    with pytest.raises(ValueError, match="max_pointing_deg must be in 0..90"):
        flight_set_poses(10, trajectories=2, max_pointing_deg=-1.0)
    with pytest.raises(ValueError, match="stream must be a non-negative integer"):
        flight_set_poses(10, trajectories=2, stream=-1)
    with pytest.raises(ValueError, match="training draws simulated rendezvous"):
        datasets.get_recipe("imitation-25", training=True)


@pytest.fixture(scope="module")
def clean_and_noisy(tmp_path_factory):
    root = tmp_path_factory.mktemp("sets")
    out = {}
    for name in ("clean", "gaussian-5", "uncentered-3"):
        path = datasets.synthesize(name, root / name, scale=0.02, shard_size=16, processes=1, progress=False)
        out[name] = store.Dataset(path)
    return out


def test_synthesized_clean_set(clean_and_noisy):
    ds = clean_and_noisy["clean"]
    assert store.verify(ds.path) == []
    assert len(ds) == 32 and ds.image_shape == (227, 227)
    assert ds.manifest["splits"] == {"train": 19, "val": 6, "test": 7}
    assert ds.manifest["params"]["recipe"] == "clean"
    images = ds.images(np.arange(len(ds)))
    assert images.dtype == np.uint8 and (images.reshape(32, -1).max(axis=1) > 10).all()  # the target in each


def test_noise_set_is_clean_plus_noise_of_the_right_variance(clean_and_noisy):
    clean, noisy = clean_and_noisy["clean"], clean_and_noisy["gaussian-5"]
    ids = np.arange(len(clean))
    a, b = clean.images(ids), noisy.images(ids)
    np.testing.assert_array_equal(b, sensor.gaussian_noise(a, 0.05, seed=0, indices=ids))
    # On the black background the noise is clipped at 0: the variance of max(0, X), X ~ N(0, s^2), is
    # s^2 (1/2 - 1/(2 pi)), the mean s / sqrt(2 pi).
    bg = b[a == 0].astype(float) / 255
    s = np.sqrt(0.05)
    assert bg.mean() == pytest.approx(s / np.sqrt(2 * np.pi), rel=0.02)
    assert bg.var() == pytest.approx(s**2 * (0.5 - 1 / (2 * np.pi)), rel=0.03)


def test_uncentered_set_moves_the_target_by_the_expected_pixels(clean_and_noisy):
    clean, off = clean_and_noisy["clean"], clean_and_noisy["uncentered-3"]
    ids = np.arange(len(clean))
    shifts = []
    for a, b in zip(clean.images(ids), off.images(ids), strict=True):
        ca = np.array(ndimage.center_of_mass(a > 0))
        cb = np.array(ndimage.center_of_mass(b > 0))
        shifts.append(cb - ca)
    expected = PAPER_CAMERA.fx * 0.2 / 3.0  # 26.8 px along both axes, t = [0.2, 0.2, 3]
    np.testing.assert_allclose(np.median(shifts, axis=0), [expected, expected], atol=1.5)


@pytest.mark.parametrize(
    "kwargs, fault",
    [
        ({"n": 0}, "n must be an integer >= 2"),
        ({"m": 0}, "m must be an integer >= 1"),
        ({"radii": (-3.0,)}, "radii must be finite and > 0"),
    ],
)
def test_impossible_recipes_are_refused(kwargs, fault):
    with pytest.raises(ValueError, match=fault):
        datasets.get_recipe("clean", **kwargs)


def test_unknown_recipe():
    with pytest.raises(ValueError, match="unknown recipe 'clean-9'"):
        datasets.get_recipe("clean-9")
