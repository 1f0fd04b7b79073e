"""The target-centred views of the ``efficientnet-zoom`` and ``efficientnet-centred`` trunks, against the boxes,
scales and shifts worked out by hand."""

import numpy as np
import pytest

from jaxpose.learn.trunks import ZOOM_LEVEL, ZOOM_MARGIN, zoomed


def _extent(mask: np.ndarray) -> tuple[float, float, float, float]:
    """Height, width and centre (row, column) of a mask's pixels."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1, (rows[0] + rows[-1]) / 2, (cols[0] + cols[-1]) / 2


@pytest.mark.parametrize("level", [60, 200])
def test_a_rectangle_is_centred_and_scaled_to_fill_the_frame_by_its_margin(level):
    image = np.zeros((1, 99, 99), np.uint8)
    image[0, 40:50, 10:30] = level  # 10 rows x 20 columns, centre (44.5, 19.5)
    out = np.asarray(zoomed(image))[0]
    # the square's side is 1.25 x 20 = 25 px, drawn over 99 px: the rectangle grows 99 / 25 = 3.96 times and
    # its centre moves to the frame's centre (49, 49)
    grow = 99 / (ZOOM_MARGIN * 20)
    h, w, r, c = _extent(out > 0.5 * out.max())
    assert h == pytest.approx(10 * grow, abs=2.0) and w == pytest.approx(20 * grow, abs=2.0)
    assert r == pytest.approx(49, abs=1.0) and c == pytest.approx(49, abs=1.0)
    # brightened: the rectangle's inside reads 255 whatever its level, black stays black
    assert out[49, 49] == pytest.approx(255, abs=1e-3) and out[2, 2] == 0 and out[96, 96] == 0


def test_brightening_is_the_square_root_of_the_share_of_the_brightest_pixel():
    image = np.zeros((1, 64, 64), np.uint8)
    image[0, 16:48, 16:48] = 100
    image[0, 26:38, 26:38] = 25  # a quarter of the brightest level: 255 sqrt(1/4) = 127.5 once zoomed
    out = np.asarray(zoomed(image))[0]
    assert out[32, 32] == pytest.approx(127.5, abs=0.5)


def test_an_image_without_a_target_is_left_in_place_and_a_black_one_stays_black():
    dim = np.full((1, 32, 32), ZOOM_LEVEL // 2, np.uint8)  # none above the level: no box, only the gain
    dim[0, 0, 0] = 2 * (ZOOM_LEVEL // 2)
    out = np.asarray(zoomed(dim))[0]
    assert out[0, 0] == pytest.approx(255, abs=1e-3) and out[5, 5] == pytest.approx(255 * np.sqrt(0.5), abs=1e-3)
    black = np.asarray(zoomed(np.zeros((2, 32, 32), np.uint8)))
    assert np.isfinite(black).all() and (black == 0).all()


def test_the_scale_code_peaks_at_the_zoomed_squares_size_and_moves_one_octave_per_doubling():
    from jaxpose.learn.trunks import SCALE_CENTRES, SCALE_HEIGHT, zoom_scale

    small, large = np.zeros((2, 1, 99, 99), np.uint8)
    small[0, 40:50, 10:30] = 90  # larger side 20: a square of 25 px, log2(25 / 99) = -1.99
    large[0, 20:40, 10:50] = 90  # larger side 40: 50 px, one octave up
    a, b = np.asarray(zoom_scale(small))[0], np.asarray(zoom_scale(large))[0]
    want = np.log2(ZOOM_MARGIN * 20 / 99)
    peak = int(np.argmin(np.abs(np.asarray(SCALE_CENTRES) - want)))
    assert int(np.argmax(a)) == peak and int(np.argmax(b)) == peak + 4  # centres a quarter octave apart
    assert a[peak] == pytest.approx(SCALE_HEIGHT * np.exp(-0.5 * ((want - SCALE_CENTRES[peak]) / 0.25) ** 2))


def test_centroid_centring_moves_a_rectangle_by_the_whole_pixels_worked_out_by_hand():
    from jaxpose.learn.trunks import centroid_centred

    image = np.zeros((2, 99, 99), np.uint8)
    image[0, 40:51, 10:31] = 90  # rows 40..50, centroid 45; columns 10..30, centroid 20: to (49, 49) by (4, 29)
    image[1, 0:3, 90:99] = 7  # against a corner, centroid (1, 94): moved by (48, -45), nothing falls off
    out = np.asarray(centroid_centred(image))
    want = np.zeros_like(image)
    want[0, 44:55, 39:60] = 90
    want[1, 48:51, 45:54] = 7
    np.testing.assert_array_equal(out, want)
    # a level at or below ZOOM_LEVEL is not the target's: an image of only such pixels stays as it is
    dim = np.zeros((1, 99, 99), np.uint8)
    dim[0, 5:9, 5:9] = ZOOM_LEVEL
    np.testing.assert_array_equal(np.asarray(centroid_centred(dim)), dim)


def test_centroid_centring_gives_one_view_wherever_the_target_lies():
    """A render of the Tango moved by whole pixels (all of it still in the frame) has the same centred view as
    the render itself: what the head reads does not depend on where the target was."""
    from jaxpose.learn.trunks import centroid_centred
    from jaxpose.pose.camera import PAPER_CAMERA
    from jaxpose.render import Renderer, scene

    with Renderer(scene.tango(), PAPER_CAMERA) as r:
        image = r.render(np.array([[0.9, 0.1, -0.3, 0.3]]) / np.linalg.norm([0.9, 0.1, -0.3, 0.3]), [[0, 0, 9.0]])
    ys, xs = np.nonzero(image[0] > ZOOM_LEVEL)
    assert 20 < ys.min() and ys.max() < 206 and 20 < xs.min() and xs.max() < 206  # room to move it 20 px
    views = [
        np.asarray(centroid_centred(np.roll(image, (dv, du), axis=(1, 2))))[0]
        for dv, du in [(0, 0), (17, -9), (-20, 20), (3, 0)]
    ]
    for v in views[1:]:
        np.testing.assert_array_equal(v, views[0])
    vv, uu = np.nonzero(views[0] > ZOOM_LEVEL)
    assert abs(vv.mean() - 113) <= 0.5 and abs(uu.mean() - 113) <= 0.5


def test_the_centred_pixels_trunk_reads_a_moved_target_as_the_same_target_at_the_centre():
    """``pixels-centred`` (the tiny scale's centred trunk): a rectangle anywhere in the frame gives the raw-pixel
    features of the same rectangle drawn by hand at the centre, and an identity of its own in the feature cache."""
    from jaxpose.learn import make_trunk

    plain, centred = make_trunk("pixels"), make_trunk("pixels-centred")
    at_centre = np.zeros((1, 99, 99), np.uint8)
    at_centre[0, 44:55, 39:60] = 90  # rows 44..54 and columns 39..59: centroid (49, 49), the frame's centre
    moved = np.zeros((2, 99, 99), np.uint8)
    moved[0, 40:51, 10:31] = 90  # the same rectangle, off centre by (-4, -29)
    moved[1, 70:81, 60:81] = 90  # and by (+26, +21)
    want = np.asarray(plain.apply(at_centre))[0]
    got = np.asarray(centred.apply(moved))
    for row in got:
        np.testing.assert_allclose(row, want, atol=1e-6)
    assert not np.allclose(np.asarray(plain.apply(moved))[0], want)  # the plain trunk sees where it lies
    assert centred.identity != plain.identity and centred.dim == plain.dim
