"""PNG writing and line drawing for figures."""

from __future__ import annotations

import numpy as np
import pytest

from cropfollow.drawing import draw_segment, read_png, write_png


def test_png_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
    write_png(tmp_path / "a.png", rgb)
    np.testing.assert_array_equal(read_png(tmp_path / "a.png"), rgb)
    grey = rgb[:, :, 0].copy()
    write_png(tmp_path / "g.png", grey)
    np.testing.assert_array_equal(read_png(tmp_path / "g.png"), grey)
    with pytest.raises(ValueError, match="uint8 images"):
        write_png(tmp_path / "bad.png", np.zeros((4, 4, 2), np.uint8))


def test_draw_segment_hits_the_endpoints_and_clips() -> None:
    img = np.zeros((20, 30, 3), np.uint8)
    draw_segment(img, (2, 3), (25, 15), (255, 0, 0))
    assert tuple(img[3, 2]) == (255, 0, 0) and tuple(img[15, 25]) == (255, 0, 0)
    draw_segment(img, (-100, -100), (100, 100), (0, 255, 0))  # partly outside: no error
    assert tuple(img[10, 10]) == (0, 255, 0)
