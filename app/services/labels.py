"""Frame labels: a person's annotation through the paper's ground-truthing geometry
(``cropfollow.rows.label_from_annotation``) with the robot's camera, stored with who and when.

A frame has at most one current label; saving another supersedes it (the old row keeps its
values, with when and by which row it was superseded), so a frame's history stays. A label
keeps the camera it was computed with: a later calibration does not change stored values
(saving the frame's label again computes it with the new one).
"""

from __future__ import annotations

import json
import math
import sqlite3
from dataclasses import dataclass
from typing import Any

from app.db import now_utc
from app.schemas.clips import AnnotationBody, CameraIntrinsics, LabelComputed
from app.services.calibration import LabelCamera
from app.services.clips import frame_url
from cropfollow.rows import (
    Annotation,
    AnnotationError,
    RowLabel,
    label_from_annotation,
    undistort_annotation,
)

# LabelPublic's columns: the label and its clip's robot and run.
COLUMNS = "l.*, c.robot_id, c.run_id"
FROM = "clip_labels l JOIN clips c ON c.sha256 = l.sha256"


@dataclass(frozen=True)
class Computed:
    annotation: Annotation
    label: RowLabel
    camera: LabelCamera

    def public(self) -> LabelComputed:
        return LabelComputed(
            heading_deg=self.label.heading_deg,
            distance_ratio=self.label.distance_ratio,
            roll_deg=self.label.roll_deg,
            pitch_deg=self.label.pitch_deg,
            camera=CameraIntrinsics(**self.camera.camera.to_dict()),
            calibration_id=self.camera.calibration_id,
        )


def compute(
    body: AnnotationBody, image: str, frame_size: tuple[int, int], camera: LabelCamera
) -> Computed:
    """φ, d, roll and pitch of ``body`` drawn on a frame of ``frame_size`` (whose image is
    ``image``); AnnotationError with the geometry's reason when it refuses it."""
    width, height = frame_size
    if tuple(body.image_size) != frame_size:
        raise AnnotationError(
            f"image_size {body.image_size[0]}x{body.image_size[1]} is not the frame's "
            f"{width}x{height}; annotate in the frame's pixels"
        )
    raw: dict[str, Any] = body.model_dump()
    raw["image"] = body.image or image
    annotation = Annotation.from_dict(raw)
    # the tablet annotates the frame as the lens recorded it
    label = label_from_annotation(undistort_annotation(annotation, camera.camera), camera.camera)
    values = (label.heading_deg, label.distance_ratio, label.roll_deg, label.pitch_deg)
    if not all(math.isfinite(v) for v in values):
        raise AnnotationError(
            "the geometry gives no finite heading, ratio, roll or pitch for these lines; "
            "check that each row line follows its row towards the horizon"
        )
    return Computed(annotation, label, camera)


def save(
    conn: sqlite3.Connection, sha256: str, frame_index: int, computed: Computed, who: str
) -> dict[str, Any]:
    """Store the frame's label, superseding its current one; returns LabelPublic's fields."""
    now = now_utc()
    label = computed.label
    old = conn.execute(
        "SELECT id FROM clip_labels WHERE sha256 = ? AND frame_index = ? "
        "AND superseded_utc IS NULL",
        (sha256, frame_index),
    ).fetchone()
    if old is not None:  # first: the unique index allows one current label per frame
        conn.execute("UPDATE clip_labels SET superseded_utc = ? WHERE id = ?", (now, old["id"]))
    cur = conn.execute(
        "INSERT INTO clip_labels (sha256, frame_index, annotation, heading_deg, distance_ratio, "
        "roll_deg, pitch_deg, camera, calibration_id, labelled_by, labelled_utc) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (
            sha256,
            frame_index,
            json.dumps(computed.annotation.to_dict()),
            label.heading_deg,
            label.distance_ratio,
            label.roll_deg,
            label.pitch_deg,
            json.dumps(computed.camera.camera.to_dict()),
            computed.camera.calibration_id,
            who,
            now,
        ),
    )
    new_id = int(cur.lastrowid or 0)
    if old is not None:
        conn.execute("UPDATE clip_labels SET superseded_by = ? WHERE id = ?", (new_id, old["id"]))
    return get(conn, new_id)  # type: ignore[return-value]


def get(conn: sqlite3.Connection, label_id: int) -> dict[str, Any] | None:
    row = conn.execute(f"SELECT {COLUMNS} FROM {FROM} WHERE l.id = ?", (label_id,)).fetchone()
    return public(row) if row else None


def current_of_clip(conn: sqlite3.Connection, sha256: str) -> list[dict[str, Any]]:
    rows = conn.execute(
        f"SELECT {COLUMNS} FROM {FROM} WHERE l.sha256 = ? AND l.superseded_utc IS NULL "
        "ORDER BY l.frame_index",
        (sha256,),
    ).fetchall()
    return [public(r) for r in rows]


def public(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    d["annotation"] = json.loads(d["annotation"])
    d["camera"] = json.loads(d["camera"])
    d["frame_url"] = frame_url(d["sha256"], d["frame_index"])
    return d
