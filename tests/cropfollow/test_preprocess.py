"""The network's input: the area resize is the same integers on every path, and bad frames are
refused."""

from __future__ import annotations

import numpy as np
import pytest

from cropfollow.preprocess import InputSpec, prepare, resize_rgb


def _block_mean_rgb(frame_bgr: np.ndarray, width: int, height: int) -> np.ndarray:
    """The definition: each output pixel the rounded mean of its block, channels reversed."""
    h, w = frame_bgr.shape[:2]
    fx, fy = w // width, h // height
    n = fx * fy
    blocks = frame_bgr.reshape(height, fy, width, fx, 3).astype(np.uint32).sum(axis=(1, 3))
    return ((blocks + n // 2) // n).astype(np.uint8)[:, :, ::-1]


@pytest.mark.parametrize(
    ("src", "dst"),
    [
        ((320, 240), (160, 120)),
        ((320, 240), (80, 60)),
        ((640, 480), (160, 120)),
        ((320, 240), (160, 80)),
    ],
)
def test_integer_downscales_are_the_rounded_block_means_bit_for_bit(src, dst) -> None:
    rng = np.random.default_rng(7)
    for _ in range(10):
        frame = rng.integers(0, 256, (src[1], src[0], 3), dtype=np.uint8)
        out = resize_rgb(frame, *dst)
        assert out.shape == (dst[1], dst[0], 3) and out.flags.c_contiguous
        np.testing.assert_array_equal(out, _block_mean_rgb(frame, *dst))
    white = np.full((src[1], src[0], 3), 255, np.uint8)
    assert (resize_rgb(white, *dst) == 255).all()  # no overflow at the top of the range


def test_same_size_swaps_channels_and_other_sizes_interpolate() -> None:
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[..., 0] = 200  # blue in BGR
    assert (resize_rgb(frame, 320, 240)[..., 2] == 200).all()
    out = resize_rgb(frame, 100, 70)  # not a divisor: bilinear at pixel centres
    assert out.shape == (70, 100, 3) and (out[..., 2] == 200).all() and (out[..., 0] == 0).all()


def test_a_grey_frame_is_refused_and_prepare_makes_one_batch() -> None:
    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) colour frame"):
        resize_rgb(np.zeros((240, 320), np.uint8), 160, 120)
    x = prepare(np.zeros((240, 320, 3), np.uint8), InputSpec(160, 120))
    assert x.shape == (1, 3, 120, 160) and x.dtype == np.float32
    assert x[0, 0, 0, 0] == pytest.approx(-0.485 / 0.229, rel=1e-6)
