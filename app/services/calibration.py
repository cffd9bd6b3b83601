"""Robots' camera calibrations: the camera a robot's frames are labelled with.

Each calibration set is a row of ``robot_cameras`` (with who and when); the newest is the
robot's. A robot with none is labelled with ``cropfollow.camera.Camera.default()``, the
camera of the simulator's and the shipped model's frames. Frames of another size than the
calibration's use it resized (``Camera.resized``): a robot keeps its frames at the camera's
size or resizes them to the network's input, never crops them (docs/flywheel.md).
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass

from app.db import now_utc
from app.schemas.clips import CameraCalibration, CameraIntrinsics
from cropfollow.camera import Camera


@dataclass(frozen=True)
class LabelCamera:
    """The camera to label a frame with and the calibration row it came from (None: the
    default camera)."""

    camera: Camera
    calibration_id: int | None


def _latest(conn: sqlite3.Connection, robot_id: int) -> sqlite3.Row | None:
    return conn.execute(
        "SELECT * FROM robot_cameras WHERE robot_id = ? ORDER BY id DESC LIMIT 1", (robot_id,)
    ).fetchone()


def current(conn: sqlite3.Connection, robot_id: int) -> CameraCalibration:
    """The robot's calibration, or the default camera when none is set."""
    row = _latest(conn, robot_id)
    if row is None:
        return CameraCalibration(
            robot_id=robot_id,
            camera=CameraIntrinsics(**Camera.default().to_dict()),
            default=True,
            id=None,
            set_by=None,
            set_utc=None,
        )
    return CameraCalibration(
        robot_id=robot_id,
        camera=CameraIntrinsics.model_validate_json(row["camera"]),
        default=False,
        id=row["id"],
        set_by=row["set_by"],
        set_utc=row["set_utc"],
    )


def camera_for(conn: sqlite3.Connection, robot_id: int, width: int, height: int) -> LabelCamera:
    """The camera for the robot's frames of ``width`` x ``height``."""
    calibration = current(conn, robot_id)
    camera = Camera(**calibration.camera.model_dump())
    if (camera.width, camera.height) != (width, height):
        camera = camera.resized(width, height)
    return LabelCamera(camera, calibration.id)


def check_camera(intrinsics: CameraIntrinsics) -> Camera:
    """The ``Camera``; CameraError saying what is wrong with it."""
    return Camera(**intrinsics.model_dump(include=set(CameraIntrinsics.model_fields)))


def set_calibration(
    conn: sqlite3.Connection, robot_id: int, camera: Camera, who: str
) -> CameraCalibration:
    conn.execute(
        "INSERT INTO robot_cameras (robot_id, camera, set_by, set_utc) VALUES (?, ?, ?, ?)",
        (robot_id, CameraIntrinsics(**camera.to_dict()).model_dump_json(), who, now_utc()),
    )
    return current(conn, robot_id)
