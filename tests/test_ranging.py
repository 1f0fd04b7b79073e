"""The range zoom of the classifier's view (jaxpose.refine.ranging) on real renders: the target's extent against
the pinhole projection of the model, the range estimate against the true ranges, and the zoomed view against the
render of the pose at the range it stands for."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxpose.pose.camera import PAPER_CAMERA, Camera, project
from jaxpose.refine import (
    VIEWS,
    centred,
    classifier_view,
    extent_constant,
    range_zoom,
    target_centroid,
    target_extent,
    view_change,
)
from jaxpose.refine.views import view_turn
from jaxpose.render import Lighting, Renderer, scene

RADII = (8.0, 9.0, 10.0, 11.0, 12.0)  # the 3000-label grid's


@pytest.fixture(scope="module")
def tango():
    return scene.tango()


@pytest.fixture(scope="module")
def renderer(tango):
    with Renderer(tango, PAPER_CAMERA, lighting=Lighting(), samples=4) as r:
        yield r


@pytest.fixture(scope="module")
def constant(tango):
    return extent_constant(tango, PAPER_CAMERA, RADII)


@pytest.fixture(scope="module")
def flight(renderer):
    """24 random attitudes at 6-14 m (a flight's ranges, beyond the grid's), up to 0.5 m off the boresight."""
    n, rng = 24, np.random.default_rng(3)
    q = Rotation.random(n, random_state=3).as_quat(scalar_first=True)
    t = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(6, 14, n)], 1)
    return q, t, renderer.render(q, t)


def test_the_extent_is_within_the_pinhole_projection_of_the_models_vertices(tango, flight):
    """The foreground is inside the silhouette (its unlit parts may be left out): its widest extent is at most the
    projected vertices' widest extent over the same directions (up to the pixels its edges blur into), and most
    of it."""
    q, t, images = flight
    angles = np.linspace(0, np.pi, 16, endpoint=False)
    for im, qq, tt in zip(images, q, t):
        uv = np.asarray(project(PAPER_CAMERA, tango.vertices, qq, tt), np.float64)
        p = uv @ np.stack([np.cos(angles), np.sin(angles)])
        projected = float((p.max(0) - p.min(0)).max())
        assert 0.6 * projected <= target_extent(im) <= projected + 3.0, (target_extent(im), projected)
    assert np.isnan(target_extent(np.zeros((227, 227), np.uint8)))


def test_the_range_estimate_reads_the_true_range_from_the_size(constant, flight):
    """Calibrated on renders at the grid's ranges only, the estimate reads ranges from 6 to 14 m without knowing the
    attitude: unbiased (median within 5 %), within 20 % on most images and 45 % on all (a view whose widest
    part is unlit looks smaller); the constant is the pinhole's f x size (402 px x about 1.1 m)."""
    _, t, images = flight
    ratio = constant / np.array([target_extent(im) for im in images]) / np.linalg.norm(t, axis=1)
    assert np.all((ratio > 0.7) & (ratio < 1.45)), ratio.round(3)
    assert np.mean(np.abs(ratio - 1) < 0.2) >= 0.8 and abs(np.median(ratio) - 1) < 0.05, ratio.round(3)
    assert 0.8 < constant / PAPER_CAMERA.fx < 1.5
    # another seed of renders gives nearly the same constant
    assert extent_constant(scene.tango(), PAPER_CAMERA, RADII, seed=1, count=200) == pytest.approx(constant, rel=0.03)


def test_range_zoom_is_one_inside_the_grid_and_the_estimate_over_its_nearest_range_outside():
    assert range_zoom(441.0 / 10.0, 441.0, RADII) == 1.0
    assert range_zoom(441.0 / 6.0, 441.0, RADII) == pytest.approx(6.0 / 8.0)
    assert range_zoom(441.0 / 14.0, 441.0, RADII) == pytest.approx(14.0 / 12.0)
    assert range_zoom(float("nan"), 441.0, RADII) == 1.0 and range_zoom(0.0, 441.0, RADII) == 1.0
    with pytest.raises(ValueError, match="extent constant must be"):
        range_zoom(40.0, float("nan"), RADII)


def test_the_zoomed_view_is_the_render_at_the_range_it_stands_for(renderer, constant):
    """A target at 6.2 m or 13.6 m: the +range view shows it as large as at the nearest grid range, and close to
    the render of the same attitude at its true range over the zoom (weak perspective: the target's depth is
    small against its range), much closer than the image itself. Off centre, the shift comes first (the same
    pixels as ``centred``). Inside the grid's ranges nothing is zoomed."""
    cam = renderer.camera
    q = Rotation.from_euler("xyz", [30, -20, 70], degrees=True).as_quat(scalar_first=True)

    def iou(a, b):
        a, b = a > 5, b > 5
        return (a & b).sum() / (a | b).sum()

    for t in ([0.0, 0.0, 6.2], [0.0, 0.0, 13.6], [0.6, -0.4, 6.2]):
        t = np.array(t)
        image = renderer.render(q[None], t[None])[0]
        view, change = classifier_view(image, cam, "shift+range", constant=constant, radii=RADII)
        assert change.zoom == pytest.approx(range_zoom(target_extent(image), constant, RADII)) and change.moved
        assert np.linalg.norm(t) / change.zoom == pytest.approx(8.0 if t[2] < 8 else 12.0, rel=0.1)
        assert 7.5 < constant / target_extent(view) < 12.5  # the view's own range estimate is on the grid's
        assert change.shift == centred(image)[1]
        expected = renderer.render(q[None], np.array([[0.0, 0.0, np.linalg.norm(t) / change.zoom]]))[0]
        if any(change.shift):  # both with the target's centroid on the centre; the shift stands for a 7 deg turn
            expected = centred(expected, 0.0)[0]
            assert iou(view, expected) > 0.8 and iou(view, expected) > iou(centred(image)[0], expected)
        else:  # measured 0.97 and 0.91, against 0.64 and 0.63 for the image as it is
            assert iou(view, expected) > 0.88 and iou(view, expected) > iou(image, expected) + 0.15
    inside = renderer.render(q[None], np.array([[0.0, 0.0, 10.0]]))[0]
    same, change = classifier_view(inside, cam, "shift+range", constant=constant, radii=RADII)
    assert change.zoom == 1.0 and not change.moved and same is inside


def test_the_turned_and_zoomed_view_is_the_render_of_the_turned_camera_with_the_zoomed_focal_length(renderer, constant):
    """turn+range: the turn of ``view_turn`` and the zoom, in one resample, exactly the camera turned onto the
    target with its focal length times the zoom (pinhole)."""
    cam = renderer.camera
    q = Rotation.from_euler("xyz", [-50, 15, 20], degrees=True).as_quat(scalar_first=True)
    t = np.array([1.0, 0.8, 6.3])
    image = renderer.render(q[None], t[None])[0]
    view, change = classifier_view(image, cam, "turn+range", constant=constant, radii=RADII)
    assert change.shift is None and change.zoom < 0.95
    np.testing.assert_allclose(change.turn, view_turn(target_centroid(image), cam), atol=1e-12)
    turn = Rotation.from_quat(np.array(change.turn)[[1, 2, 3, 0]])
    seen_q = (turn.inv() * Rotation.from_quat(q[[1, 2, 3, 0]])).as_quat(scalar_first=True)
    zoomed = Camera(cam.width, cam.height, cam.fx * change.zoom, cam.fy * change.zoom, cam.cx, cam.cy)
    with Renderer(renderer.model, zoomed, lighting=renderer.lighting, samples=4) as other:
        expected = other.render(seen_q[None], turn.inv().apply(t)[None])[0]
    a, b = view > 5, expected > 5
    assert (a & b).sum() / (a | b).sum() > 0.9
    assert view_change(image, cam, "turn+range", constant=constant, radii=RADII) == change


def test_views_are_refused_by_name_and_the_command_line_offers_every_view(flight):
    image = flight[2][0]
    with pytest.raises(ValueError, match="view must be one of shift, turn, shift\\+range, turn\\+range"):
        classifier_view(image, PAPER_CAMERA, "zoom")
    with pytest.raises(ValueError, match="needs the extent constant"):
        view_change(image, PAPER_CAMERA, "shift+range")
    from jaxpose.cli import build_parser

    parser = build_parser()
    sub = next(
        a for a in parser._actions if a.dest == "command" or getattr(a, "choices", None) and "refine" in a.choices
    )
    view = next(a for a in sub.choices["refine"]._actions if a.dest == "view")
    assert tuple(view.choices) == VIEWS
