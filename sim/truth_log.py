"""The simulator's ground truth for every camera frame of a run, written beside the run:
what lets the flywheel demo label a robot's clips automatically, through the same labelling
API a person uses in the tablet (it stands in for the person; a real robot has no such file).

One JSON line per frame the agent reads: the frame's ``stamp_s`` and ``seq`` (the world's
clock and frame counter: how a clip's frame records name it), the true heading φ and ratio
d, the camera's roll, pitch and height, and the annotation a careful person would draw on
that frame (``cropfollow.rows.annotation_from_pose``: the two row lines and the horizon or
stalk points), or null where the geometry has none (the camera outside the lane).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO, Any

from robot_agent.hardware import Camera, CameraFrame
from sim.world import SimWorld


class TruthLog:
    """Appends each frame's truth to PATH (JSON lines); ``camera`` wraps a row's camera."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file: IO[str] = path.open("a", encoding="utf-8")
        self.row = 0

    def camera(self, inner: Camera, world: SimWorld) -> Camera:
        """INNER, recording WORLD's truth for each frame it hands out. The pose is the one
        the frame was rendered at: the world renders in ``step`` and the agent reads in the
        ``tick`` after it, before the world moves again."""
        self.row += 1
        return _TruthCamera(inner, world, self, self.row)

    def write(self, frame: CameraFrame, world: SimWorld, row: int) -> None:
        t = world.truth(annotation=True)
        record: dict[str, Any] = {
            "row": row,
            "stamp_s": frame.stamp_s,
            "seq": frame.seq,
            "heading_deg": t.heading_deg,
            "distance_ratio": t.distance_ratio,
            "roll_deg": t.roll_deg,
            "pitch_deg": t.pitch_deg,
            "height_m": t.height_m,
            "lane_width_m": t.d_left_m + t.d_right_m,
            "annotation": None if t.annotation is None else t.annotation.to_dict(),
        }
        self._file.write(json.dumps(record) + "\n")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> TruthLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _TruthCamera:
    def __init__(self, inner: Camera, world: SimWorld, log: TruthLog, row: int) -> None:
        self._inner, self._world, self._log, self._row = inner, world, log, row

    def read(self) -> CameraFrame | None:
        frame = self._inner.read()
        if frame is not None:
            self._log.write(frame, self._world, self._row)
        return frame


def read_truth(path: Path) -> list[dict[str, Any]]:
    """The records of a truth log, in order."""
    with path.open(encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
