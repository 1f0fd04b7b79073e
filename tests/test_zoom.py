"""The target-centred view of the ``efficientnet-zoom`` trunk, against the box and scale worked out by hand."""

import numpy as np
import pytest

from jaxpose.learn.trunks import ZOOM_MARGIN, zoomed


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
    dim = np.full((1, 32, 32), 10, np.uint8)  # below the level everywhere: no box, only the gain
    dim[0, 0, 0] = 20
    out = np.asarray(zoomed(dim))[0]
    assert out[0, 0] == pytest.approx(255, abs=1e-3) and out[5, 5] == pytest.approx(255 * np.sqrt(0.5), abs=1e-3)
    black = np.asarray(zoomed(np.zeros((2, 32, 32), np.uint8)))
    assert np.isfinite(black).all() and (black == 0).all()
