import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.pose import so3
from jaxpose.pose.camera import PAPER_CAMERA, Camera, project
from jaxpose.render.gl import gl_projection, gl_view


def test_paper_camera_intrinsics():
    c = PAPER_CAMERA
    assert (c.width, c.height) == (227, 227)
    assert c.fx == pytest.approx(402.4, abs=0.05)  # f = (227/2) / tan(15.75 deg), docs/paper_readings.md
    assert (c.cx, c.cy) == (113.0, 113.0)
    assert c.fov_deg[0] == pytest.approx(31.5)


def _random_pose(rng):
    r = Rotation.random(random_state=rng)
    return so3.from_xyzw(r.as_quat()), r, np.array([0.3, -0.2, 5.0])


def test_project_matches_scipy_pinhole():
    rng = np.random.default_rng(0)
    cam = Camera(320, 240, 300.0, 310.0, 150.3, 130.7)
    pts = rng.normal(size=(20, 3))
    q, r, t = _random_pose(rng)
    x = r.apply(pts) + t
    expected = np.stack([cam.fx * x[:, 0] / x[:, 2] + cam.cx, cam.fy * x[:, 1] / x[:, 2] + cam.cy], -1)
    np.testing.assert_allclose(np.asarray(project(cam, pts, q, t)), expected, rtol=1e-12)
    # same thing with the intrinsic matrix
    h = (cam.K @ x.T).T
    np.testing.assert_allclose(np.asarray(project(cam, pts, q, t)), h[:, :2] / h[:, 2:], rtol=1e-12)


def test_gl_matrices_put_points_at_pixel_centres_plus_half():
    """Window coordinates from the GL matrices equal the pinhole pixel plus OpenGL's half-pixel offset."""
    rng = np.random.default_rng(1)
    cam = Camera(320, 240, 300.0, 310.0, 150.3, 130.7)
    pts = rng.normal(size=(20, 3)) * 0.5
    q, _, t = _random_pose(rng)
    clip = (gl_projection(cam, 1.0, 10.0) @ gl_view(q, t) @ np.c_[pts, np.ones(20)].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    window = np.stack([(ndc[:, 0] + 1) / 2 * cam.width, (ndc[:, 1] + 1) / 2 * cam.height], -1)
    np.testing.assert_allclose(window - 0.5, np.asarray(project(cam, pts, q, t)), atol=1e-9)
    assert np.all(np.abs(ndc[:, 2]) < 1)  # inside the depth range
    # the near and far planes map to -1 and +1
    for z, d in ((1.0, -1.0), (10.0, 1.0)):
        c = gl_projection(cam, 1.0, 10.0) @ np.array([0.0, 0.0, z, 1.0])
        assert c[2] / c[3] == pytest.approx(d)


@pytest.mark.parametrize(
    "kwargs",
    [dict(width=0, height=10, fx=1, fy=1, cx=0, cy=0), dict(width=10, height=10, fx=-1, fy=1, cx=0, cy=0)],
)
def test_bad_intrinsics(kwargs):
    with pytest.raises(ValueError, match="Camera"):
        Camera(**kwargs)


@pytest.mark.parametrize("fov", [0.0, 180.0, -5.0, float("nan")])
def test_bad_fov(fov):
    with pytest.raises(ValueError, match="field of view"):
        Camera.from_fov(227, 227, fov)


def test_numpy_rotation_matrix_matches_scipy():
    from jaxpose.pose.rotations import quat_to_matrix

    r = Rotation.random(50, random_state=4)
    np.testing.assert_allclose(quat_to_matrix(so3.from_xyzw(r.as_quat())), r.as_matrix(), atol=1e-12)
