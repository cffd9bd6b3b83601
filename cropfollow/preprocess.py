"""The one definition of how a camera frame becomes the network's input.

Training (``training/``) and the robot (``robot_agent/perception.py``) both call these, with
the input size and normalisation read from the model package's manifest, so the network
sees the same numbers in the field as in training. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)  # torchvision's ImageNet statistics
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class InputSpec:
    """What the network takes: RGB of width x height, (x / 255 − mean) / std, NCHW float32."""

    width: int
    height: int
    mean_rgb: tuple[float, float, float] = IMAGENET_MEAN_RGB
    std_rgb: tuple[float, float, float] = IMAGENET_STD_RGB

    def to_dict(self) -> dict[str, object]:
        return {
            "width": self.width,
            "height": self.height,
            "channel_order": "RGB",
            "layout": "NCHW",
            "scale": "x / 255",
            "mean_rgb": list(self.mean_rgb),
            "std_rgb": list(self.std_rgb),
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> InputSpec:
        for key in ("width", "height", "mean_rgb", "std_rgb"):
            if key not in data:
                raise ValueError(f"input spec lacks {key!r}")
        if data.get("channel_order", "RGB") != "RGB" or data.get("layout", "NCHW") != "NCHW":
            raise ValueError("only RGB, NCHW inputs are supported")
        mean = tuple(float(v) for v in data["mean_rgb"])  # type: ignore[union-attr]
        std = tuple(float(v) for v in data["std_rgb"])  # type: ignore[union-attr]
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError("mean_rgb and std_rgb must be three numbers each, std > 0")
        return cls(int(data["width"]), int(data["height"]), mean, std)  # type: ignore[arg-type]


def resize_rgb(frame_bgr: NDArray[np.uint8], width: int, height: int) -> NDArray[np.uint8]:
    """BGR frame (H, W, 3) → RGB (height, width, 3) uint8, by area averaging.

    Integer down-scaling factors (320x240 → 160x120) average whole blocks; other sizes are
    sampled bilinearly at pixel centres.
    """
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) colour frame, got shape {frame_bgr.shape}")
    rgb = frame_bgr[:, :, ::-1]
    h, w = rgb.shape[:2]
    if (w, h) == (width, height):
        return np.ascontiguousarray(rgb)
    if w % width == 0 and h % height == 0:
        fx, fy = w // width, h // height
        n = fx * fy
        # block sums as fx·fy strided views added up: the same integers as a reshape and a
        # reduction over two inner axes, at a fifth of its cost (a frame a step in the sim;
        # cropfollow/ stays numpy-only, DESIGN.md's layering)
        blocks = np.full((height, width, 3), n // 2, np.uint32 if n > 256 else np.uint16)
        for dy in range(fy):
            for dx in range(fx):
                blocks += frame_bgr[dy::fy, dx::fx]
        return np.ascontiguousarray((blocks // n).astype(np.uint8)[:, :, ::-1])
    xs = (np.arange(width) + 0.5) * (w / width) - 0.5
    ys = (np.arange(height) + 0.5) * (h / height) - 0.5
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 1)
    y0 = np.clip(np.floor(ys).astype(int), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    wx = np.clip(xs - x0, 0, 1)[None, :, None]
    wy = np.clip(ys - y0, 0, 1)[:, None, None]
    img = rgb.astype(np.float32)
    top = img[y0][:, x0] * (1 - wx) + img[y0][:, x1] * wx
    bottom = img[y1][:, x0] * (1 - wx) + img[y1][:, x1] * wx
    return np.clip(np.rint(top * (1 - wy) + bottom * wy), 0, 255).astype(np.uint8)


def normalise(rgb: NDArray[np.uint8], spec: InputSpec) -> NDArray[np.float32]:
    """RGB uint8 (..., H, W, 3) → float32 (..., 3, H, W), (x / 255 − mean) / std."""
    x = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - np.asarray(spec.mean_rgb, np.float32)) / np.asarray(spec.std_rgb, np.float32)
    return np.ascontiguousarray(np.moveaxis(x, -1, -3))


def prepare(frame_bgr: NDArray[np.uint8], spec: InputSpec) -> NDArray[np.float32]:
    """One camera frame → the network's input batch (1, 3, H, W)."""
    return normalise(resize_rgb(frame_bgr, spec.width, spec.height), spec)[None]
