"""Small clips for the clip tests: frames with a stamp drawn into the image, a context."""

from __future__ import annotations

import cv2
import numpy as np

from cropfollow.camera import Camera
from robot_agent.clips.clipfile import CommandRecord, EstimateRecord, OdometryRecord
from robot_agent.clips.recorder import ClipContext, ClipRecorder, FinishedClip, Trigger
from robot_agent.clips.ring import ClipFrame, encode_jpeg

FPS = 10.0  # frames per second in these tests: 10 s before is 100 frames


def image(stamp_s: float, width: int = 64, height: int = 48) -> np.ndarray:
    """A frame whose brightness encodes its stamp (so a decoded JPEG says which it was)."""
    img = np.zeros((height, width, 3), np.uint8)
    img[:] = (round(stamp_s * 10) * 7) % 250  # 7 levels a frame apart
    cv2.putText(img, f"{stamp_s:.1f}", (2, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255))
    return img


def frame(stamp_s: float, width: int = 64, height: int = 48) -> ClipFrame:
    return ClipFrame(
        stamp_s=stamp_s,
        jpeg=encode_jpeg(image(stamp_s, width, height)),
        width=width,
        height=height,
        estimate=EstimateRecord(
            heading_deg=1.0,
            distance_ratio=0.5,
            sigma_heading_deg=0.5,
            sigma_ratio=0.01,
            initialised=True,
        ),
        command=CommandRecord(speed_mps=0.6, yaw_rate_radps=0.01),
        odometry=OdometryRecord(distance_m=stamp_s * 0.6, speed_mps=0.6),
        safety="nominal",
        model_version="sim-0.2",
    )


def context(run_id: str | None = "run-1") -> ClipContext:
    return ClipContext(
        robot_id=7,
        run_id=run_id,
        field_id=3,
        row="12",
        growth_stage="late",
        model_version="sim-0.2",
        camera=Camera.default().resized(64, 48),
    )


def drive(
    recorder: ClipRecorder,
    until_s: float,
    triggers: dict[float, str],
    start_s: float = 0.0,
) -> list[FinishedClip]:
    """Frames at FPS from ``start_s`` to ``until_s``; at each stamp in ``triggers`` (rounded to
    a frame) that trigger fires right after the frame; then a poll at the end."""
    out: list[FinishedClip] = []
    n0, n1 = round(start_s * FPS), round(until_s * FPS)
    at = {round(t * FPS): kind for t, kind in triggers.items()}
    for n in range(n0, n1 + 1):
        t = n / FPS
        out += recorder.add_frame(frame(t))
        if n in at:
            out += recorder.trigger(Trigger(at[n], t, t * 0.6), context())  # type: ignore[arg-type]
        out += recorder.poll(t)
    return out


def clip_bytes(start_s: float = 0.0, frames: int = 12) -> tuple[bytes, FinishedClip]:
    """A small finished clip: ``frames`` frames and a capture at their end."""
    rec = ClipRecorder(before_s=10.0, after_s=0.0, max_clip_s=10.0)
    for i in range(frames):
        rec.add_frame(frame(start_s + i / FPS))
    rec.trigger(Trigger("capture", start_s + (frames - 1) / FPS, 1.0), context())
    (clip,) = rec.flush()
    return clip.data(), clip
