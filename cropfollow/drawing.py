"""Small raster helpers for figures: anti-aliasing-free lines on numpy images, and PNG files.

Pure numpy and the standard library (zlib), so figures need no imaging library.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

Image = NDArray[np.uint8]


def draw_segment(
    image: Image, p: ArrayLike, q: ArrayLike, colour: tuple[int, int, int], thickness_px: int = 1
) -> None:
    """Draw the segment p→q (pixels, x right, y down) into an RGB image, in place."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        return
    length = float(np.hypot(*(q - p)))
    steps = max(2, int(np.ceil(length * 2)) + 1)
    t = np.linspace(0.0, 1.0, min(steps, 20000))[:, None]
    pts = np.rint(p + t * (q - p)).astype(int)
    r = thickness_px // 2
    h, w = image.shape[:2]
    for dx in range(-r, r + 1):
        for dy in range(-r, r + 1):
            x = pts[:, 0] + dx
            y = pts[:, 1] + dy
            keep = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            image[y[keep], x[keep]] = colour


def draw_cross(image: Image, centre: ArrayLike, size_px: int, colour: tuple[int, int, int]) -> None:
    cx, cy = np.asarray(centre, dtype=float)
    draw_segment(image, (cx - size_px, cy), (cx + size_px, cy), colour)
    draw_segment(image, (cx, cy - size_px), (cx, cy + size_px), colour)


def write_png(path: str | Path, image: Image) -> None:
    """Write an 8-bit RGB (H, W, 3) or grey (H, W) image as PNG."""
    a = np.ascontiguousarray(image, dtype=np.uint8)
    if a.ndim == 2:
        colour_type, channels = 0, 1
    elif a.ndim == 3 and a.shape[2] == 3:
        colour_type, channels = 2, 3
    else:
        raise ValueError(f"write_png takes (H, W) or (H, W, 3) uint8 images, got shape {a.shape}")
    h, w = a.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, w * channels)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)
    png = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
        + chunk(b"IEND", b"")
    )
    Path(path).write_bytes(png)


def read_png(path: str | Path) -> Image:
    """Read back an 8-bit, non-interlaced RGB or grey PNG with filter 0 (as ``write_png`` writes)."""
    data = Path(path).read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path} is not a PNG file")
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        tag = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + length
    if header is None:
        raise ValueError(f"{path} has no IHDR chunk")
    w, h, depth, colour_type, _, _, interlace = header
    channels = {0: 1, 2: 3}.get(colour_type)
    if depth != 8 or channels is None or interlace:
        raise ValueError(f"{path}: only 8-bit non-interlaced grey or RGB PNGs are supported")
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + w * channels)
    if np.any(raw[:, 0] != 0):
        raise ValueError(f"{path}: only PNG filter type 0 is supported")
    out = raw[:, 1:].reshape(h, w, channels)
    return out[:, :, 0] if channels == 1 else out
