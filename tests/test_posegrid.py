import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.pose import so3
from jaxpose.pose.posegrid import PoseGrid, assign_labels, nearest_attitude, nearest_grid_attitude, quantisation_error


def test_presets_are_the_papers_levels():
    want = {
        "6": ((3.0,), 6, 1, 6),
        "18": ((3.0, 5.0, 9.0), 6, 1, 18),
        "648": ((8.0, 9.0, 10.0, 11.0), 162, 1, 648),
        "3000": ((8.0, 9.0, 10.0, 11.0, 12.0), 60, 10, 3000),
        "15000": ((8.0, 9.0, 10.0, 11.0, 12.0), 300, 10, 15000),
    }
    for name, (radii, n, m, labels) in want.items():
        g = PoseGrid.preset(name)
        assert (g.radii, g.n, g.m, g.num_labels) == (radii, n, m, labels)
    assert PoseGrid.preset(648) == PoseGrid.preset("648")
    with pytest.raises(ValueError, match="unknown pose-grid preset '42'"):
        PoseGrid.preset("42")


def test_label_poses_are_cameras_on_spheres_looking_at_the_target():
    g = PoseGrid((4.0, 6.0), n=12, m=3)
    lab = g.labels()
    assert lab.q.shape == (72, 4) and lab.t.shape == (72, 3)
    np.testing.assert_allclose(lab.t[:, :2], 0.0)
    np.testing.assert_allclose(lab.t[:, 2], lab.radius)
    np.testing.assert_array_equal(lab.range_index, np.repeat([0, 1], 36))
    np.testing.assert_array_equal(lab.point_index[:6], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(lab.roll_index[:6], [0, 1, 2, 0, 1, 2])
    idx = np.arange(72)
    np.testing.assert_array_equal(idx, (lab.range_index * g.n + lab.point_index) * g.m + lab.roll_index)
    # x_C = R_BC x_B + t_BC puts the camera position at the camera origin.
    r = Rotation.from_quat(lab.q, scalar_first=True)
    np.testing.assert_allclose(r.apply(g.camera_positions()) + lab.t, 0.0, atol=1e-9)
    # Rolls of one camera location are 360 k / m apart about the boresight.
    rel = r[1] * r[0].inv()
    np.testing.assert_allclose(rel.magnitude(), 2 * np.pi / 3, atol=1e-9)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"radii": (), "n": 6}, "at least one range"),
        ({"radii": (3.0, -1.0), "n": 6}, "finite and > 0"),
        ({"radii": (float("nan"),), "n": 6}, "finite and > 0"),
        ({"radii": (3.0, 3.0), "n": 6}, "distinct"),
        ({"radii": (5.0, 3.0), "n": 6}, "increasing"),
        ({"radii": (3.0,), "n": 0}, "n must be an integer >= 2"),
        ({"radii": (3.0,), "n": 6.5}, "n must be an integer >= 2"),
        ({"radii": (3.0,), "n": 6, "m": 0}, "m must be an integer >= 1"),
        ({"radii": ("x",), "n": 6}, "radii must be numbers"),
    ],
)
def test_impossible_grids_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PoseGrid(**kwargs)


def _hamilton(p, q):
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def algorithm1_loop(images_q, images_r, grid):
    """A plain transcription of the paper's Algorithm 1 (nearest grid range for off-grid ranges)."""
    lab = grid.labels()
    radii = np.asarray(grid.radii)
    out = []
    for q, r in zip(images_q, images_r, strict=True):
        dist = radii[np.argmin(np.abs(radii - r))]
        label, min_ang = -1, math.inf
        for k in range(grid.num_labels):
            if lab.radius[k] == dist:
                inv = lab.q[k] * np.array([1.0, -1.0, -1.0, -1.0])
                diff = _hamilton(q, inv)
                ang = 2.0 * math.acos(min(1.0, abs(diff[0])))  # quat2axang angle
                if ang < min_ang:
                    min_ang, label = ang, k
        out.append(label)
    return np.array(out)


def test_assign_labels_equals_the_loop_transcription_of_algorithm1():
    grid = PoseGrid((8.0, 9.0, 10.0), n=12, m=4)
    rng = np.random.default_rng(3)
    q = Rotation.random(200, random_state=4).as_quat(scalar_first=True)
    q *= rng.choice([-1.0, 1.0], size=(200, 1))  # sign flips do not matter
    r = np.concatenate([rng.choice(grid.radii, 100), rng.uniform(6.0, 12.0, 100)])  # on and off the grid
    got = np.asarray(assign_labels(q, r, grid, chunk=64))
    np.testing.assert_array_equal(got, algorithm1_loop(q, r, grid))


def test_assign_labels_of_label_poses_are_the_labels_themselves():
    grid = PoseGrid.preset("3000")
    lab = grid.labels()
    got = np.asarray(assign_labels(-lab.q, lab.radius, grid))
    np.testing.assert_array_equal(got, np.arange(grid.num_labels))


def test_assign_labels_chunking_does_not_change_results():
    grid = PoseGrid.preset("648")
    q = so3.random_uniform(jax.random.key(5), (1000,))
    r = np.full(1000, 9.4)
    a = np.asarray(assign_labels(q, r, grid, chunk=1000))
    b = np.asarray(assign_labels(q, r, grid, chunk=77))
    np.testing.assert_array_equal(a, b)
    assert set(np.unique(a) // 162) == {1}  # 9.4 m is nearest to the 9 m sphere


def test_assign_labels_rejects_bad_input():
    grid = PoseGrid.preset("6")
    with pytest.raises(ValueError, match=r"q must have shape \(\*batch, 4\)"):
        assign_labels(np.zeros((3, 3)), 3.0, grid)
    with pytest.raises(ValueError, match="ranges must be finite"):
        assign_labels(np.ones((2, 4)), np.array([3.0, -1.0]), grid)


def test_nearest_attitude_angle_matches_scipy_brute_force():
    att = PoseGrid.preset("18").attitudes()
    q = Rotation.random(500, random_state=6)
    idx, ang = nearest_attitude(q.as_quat(scalar_first=True), att)
    labels = Rotation.from_quat(att, scalar_first=True)
    mags = np.stack([(q * labels[j].inv()).magnitude() for j in range(len(att))], axis=1)
    np.testing.assert_array_equal(idx, mags.argmin(1))
    np.testing.assert_allclose(ang, mags.min(1), atol=1e-7)


def test_grid_search_angles_match_scipy_brute_force_with_rolls():
    """The closed-form roll search behind assign_labels and quantisation_error, on m = 10."""
    from jaxpose.pose.posegrid import nearest_grid_attitude

    grid = PoseGrid((8.0,), n=12, m=10)
    q = Rotation.random(400, random_state=8)
    idx, ang = nearest_grid_attitude(jnp.asarray(q.as_quat(scalar_first=True)), grid)
    labels = Rotation.from_quat(grid.attitudes(), scalar_first=True)
    mags = np.stack([(q * labels[j].inv()).magnitude() for j in range(len(labels))], axis=1)
    np.testing.assert_array_equal(idx, mags.argmin(1))
    np.testing.assert_allclose(ang, mags.min(1), atol=1e-7)


def test_quantisation_error_sweep_and_vmap_over_seeds():
    fine = quantisation_error(PoseGrid.preset("648"), samples=5000, roll_free=True)
    coarse = quantisation_error(PoseGrid.preset("6"), samples=5000, roll_free=True)
    assert fine["mean_deg"] < coarse["mean_deg"]
    assert 6.0 < fine["mean_deg"] < 9.0  # a 162-point sphere: about 7.3 deg
    # nearest_attitude composes with vmap: a batch of seeds at one shape.
    att = jnp.asarray(PoseGrid.preset("6").attitudes())
    qs = jax.vmap(lambda k: so3.random_uniform(k, (256,)))(jax.random.split(jax.random.key(0), 4))
    idx, ang = jax.vmap(lambda q: nearest_attitude(q, att))(qs)
    assert idx.shape == (4, 256) and ang.shape == (4, 256)
    np.testing.assert_array_equal(idx[2], nearest_attitude(qs[2], att)[0])


@pytest.mark.parametrize("level,m", [("3000", 10), ("15000", 10)])
def test_the_pruned_roll_search_equals_the_full_search(level, m):
    """The boresight bound prunes sphere points; its answer equals brute force over every label attitude, also
    for attitudes near many points (small perturbations of the labels themselves) and on a coarse grid."""
    grid = PoseGrid.preset(level)
    rng = np.random.default_rng(11)
    q = Rotation.random(3000, random_state=12)
    near = Rotation.from_quat(grid.attitudes()[rng.integers(0, grid.attitudes_per_range, 1000)], scalar_first=True)
    near = Rotation.from_rotvec(rng.normal(scale=0.05, size=(1000, 3))) * near
    qs = np.concatenate([q.as_quat(scalar_first=True), near.as_quat(scalar_first=True)])
    idx, ang = nearest_grid_attitude(qs, grid, chunk=512)
    brute_idx, brute_ang = nearest_attitude(qs, grid.attitudes())
    np.testing.assert_allclose(ang, brute_ang, atol=1e-9)
    assert np.mean(np.asarray(idx) == np.asarray(brute_idx)) == 1.0


def test_assign_labels_keeps_leading_batch_axes():
    grid = PoseGrid.preset("648")
    q = so3.random_uniform(jax.random.key(9), (4, 25))
    got = assign_labels(q, 10.0, grid)
    assert got.shape == (4, 25)
    np.testing.assert_array_equal(got.reshape(-1), assign_labels(q.reshape(-1, 4), 10.0, grid))


def test_the_boresight_table_prunes_the_papers_grids():
    """The lookup table leaves a few sphere points per cell on the 3000- and 15000-label grids (60 and 300
    points), and none where it cannot pay (m = 1)."""
    from jaxpose.pose.posegrid import candidate_table

    assert candidate_table(60, 10, 0).shape[1] <= 6
    assert candidate_table(300, 10, 0).shape[1] <= 20
    assert candidate_table(162, 1, 0) is None
