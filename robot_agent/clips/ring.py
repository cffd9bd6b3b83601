"""The ring buffer: the last few seconds of camera frames, each JPEG-encoded as it arrives and
kept with the agent's state for that frame (docs/robot.md, "Clips").

A ``ClipFrame`` is mutable in one field only: ``perception``, which the model's result fills
in when it arrives (inference finishes after the frame entered the ring). The ring and an
open clip share the same frame objects, so a result reaches both.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from cropfollow.messages import SafetyState
from robot_agent.clips.clipfile import (
    FRAME_NAME,
    CommandRecord,
    EstimateRecord,
    FrameRecord,
    OdometryRecord,
    PerceptionRecord,
)

JPEG_QUALITY = 85  # docs/flywheel.md: frames are JPEG quality 85
STAMP_EPS_S = 1e-9  # stamps this close count as equal (sums of frame periods round)


def encode_jpeg(image: NDArray[np.uint8], quality: int = JPEG_QUALITY) -> bytes:
    """A BGR uint8 (H, W, 3) frame as JPEG bytes."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
        raise ValueError(
            f"a clip frame is a BGR uint8 (H, W, 3) image, got {image.dtype} {image.shape}"
        )
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} frame as JPEG")
    return buf.tobytes()


@dataclass(eq=False)
class ClipFrame:
    """One kept frame: its JPEG and the agent's state for it."""

    stamp_s: float  # capture time, the robot's clock
    jpeg: bytes
    width: int
    height: int
    estimate: EstimateRecord
    command: CommandRecord | None
    odometry: OdometryRecord
    safety: SafetyState
    model_version: str | None
    perception: PerceptionRecord | None = None

    def record(self, index: int) -> FrameRecord:
        return FrameRecord(
            index=index,
            stamp_s=self.stamp_s,
            image=FRAME_NAME.format(index=index),
            width=self.width,
            height=self.height,
            perception=self.perception,
            estimate=self.estimate,
            command=self.command,
            odometry=self.odometry,
            safety=self.safety,
            model_version=self.model_version,
        )


class FrameRing:
    """The frames of the last ``keep_s`` seconds by capture stamp (the newest frame's stamp
    minus ``keep_s`` and later), at most ``max_frames`` of them."""

    def __init__(self, keep_s: float, max_frames: int) -> None:
        if not keep_s > 0 or max_frames < 1:
            raise ValueError(f"keep_s must be > 0 s and max_frames ≥ 1, got {keep_s}, {max_frames}")
        self.keep_s = keep_s
        self._frames: deque[ClipFrame] = deque(maxlen=max_frames)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def newest_s(self) -> float | None:
        return self._frames[-1].stamp_s if self._frames else None

    def append(self, frame: ClipFrame) -> None:
        newest = self.newest_s
        if newest is not None and frame.stamp_s <= newest:
            raise ValueError(
                f"frame stamps must increase: {frame.stamp_s} after {newest} (a restarted "
                "clock needs a new ring: ClipRecorder.reset)"
            )
        self._frames.append(frame)
        while self._frames and self._frames[0].stamp_s < frame.stamp_s - self.keep_s - STAMP_EPS_S:
            self._frames.popleft()

    def since(self, after_s: float, from_s: float) -> list[ClipFrame]:
        """Frames with a stamp ≥ ``from_s`` and > ``after_s``, oldest first."""
        return [
            f for f in self._frames if f.stamp_s >= from_s - STAMP_EPS_S and f.stamp_s > after_s
        ]

    def clear(self) -> None:
        self._frames.clear()
