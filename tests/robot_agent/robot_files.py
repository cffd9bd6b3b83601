"""Files a real robot's tests need: the shipped model package and key, and a small video
file written with cv2.VideoWriter to stand in for a camera."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL

PACKAGE, KEY = DEFAULT_MODEL, DEFAULT_KEY  # the shipped model and its key
FPS = 20.0


def write_video(path: Path, frames: int, size: tuple[int, int] = (640, 480)) -> Path:
    """An MJPEG file whose frame i is a gradient with a bright column at 10·i px."""
    w, h = size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    assert out.isOpened()
    base = np.tile(np.linspace(0, 160, w, dtype=np.uint8), (h, 1))
    for i in range(frames):
        img = cv2.merge([base, base // 2, 255 - base])
        img[:, (10 * i) % w : (10 * i) % w + 8] = 255
        out.write(img)
    out.release()
    return path
