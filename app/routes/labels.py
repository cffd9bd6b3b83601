"""Frame labels (an annotation through the ground-truthing geometry, stored with who and
when), the live preview of one, and robots' camera calibrations (``app.services.labels``,
``app.services.calibration``)."""

from __future__ import annotations

import sqlite3
from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query
from starlette.concurrency import run_in_threadpool

from app.db import Database, iso_param
from app.deps import Admin, Agronomist, Db, Viewer, audit, not_found
from app.pagination import Page, Paging, filters, page
from app.routes.clips import FrameIndex, Sha256
from app.schemas.clips import (
    SHA256_PATTERN,
    AnnotationBody,
    CalibrationSet,
    CameraCalibration,
    LabelComputed,
    LabelPreviewRequest,
    LabelPublic,
    LabelSave,
)
from app.services import calibration, labels
from app.services.clips import frame_url
from app.services.robots import robot_row
from cropfollow.camera import CameraError
from cropfollow.rows import AnnotationError

router = APIRouter(tags=["labels"])
ANSWERS = {
    404: {"description": "no such clip or frame"},
    409: {"description": "the clip is still uploading"},
    422: {"description": "the geometry refuses the annotation: the reason, nothing stored"},
}


def _frame(conn: sqlite3.Connection, sha256: str, index: int) -> sqlite3.Row:
    """The stored clip's row, if it has frame ``index``; 404 / 409 otherwise."""
    row = conn.execute(
        "SELECT robot_id, state, frame_count, frame_width, frame_height FROM clips "
        "WHERE sha256 = ?",
        (sha256,),
    ).fetchone()
    if row is None:
        raise not_found(f"clip {sha256}")
    if row["state"] != "stored":
        raise HTTPException(409, f"clip {sha256} is still uploading: its frames are not here yet")
    if index >= row["frame_count"]:
        raise HTTPException(
            404, f"clip {sha256} has frames 0 to {row['frame_count'] - 1}, not {index}"
        )
    return row


def _compute(db: Database, sha256: str, index: int, body: AnnotationBody) -> labels.Computed:
    with db.read() as conn:
        row = _frame(conn, sha256, index)
        size = (row["frame_width"], row["frame_height"])
        camera = calibration.camera_for(conn, row["robot_id"], *size)
    try:
        # an annotation that names no image names the frame by its URL
        return labels.compute(body, frame_url(sha256, index), size, camera)
    except AnnotationError as exc:
        raise HTTPException(422, f"annotation refused: {exc}") from exc


@router.put("/clips/{sha256}/frames/{index}/label", responses=ANSWERS)
def save_label(
    sha256: Sha256, index: FrameIndex, body: LabelSave, db: Db, who: Agronomist
) -> LabelPublic:
    """Label a frame: the annotation is turned into heading φ, ratio d, roll and pitch with
    the robot's camera calibration (the default camera when none is set) and stored with who
    and when, replacing the frame's current label (kept in its history). An annotation the
    geometry refuses is a 422 with the reason, and nothing is stored."""
    computed = _compute(db, sha256, index, body.annotation)
    with db.write() as conn:
        saved = labels.save(conn, sha256, index, computed, who.label)
    return LabelPublic(**saved)


@router.post("/labels/preview", responses=ANSWERS)
async def preview_label(body: LabelPreviewRequest, db: Db, who: Agronomist) -> LabelComputed:
    """What an annotation of a frame gives, computed as the label would be and not stored:
    for the tablet's live φ and d while lines are dragged (reads only, no writes)."""
    computed = await run_in_threadpool(_compute, db, body.sha256, body.frame_index, body.annotation)
    return computed.public()


@router.get("/clips/{sha256}/frames/{index}/labels")
def frame_labels(
    sha256: Sha256, index: FrameIndex, db: Db, who: Viewer, paging: Paging
) -> Page[LabelPublic]:
    """A frame's labels, newest first: the current one (``superseded_utc`` null) and the ones
    it replaced."""
    with db.read() as conn:
        return page(
            conn,
            labels.FROM,
            ["l.sha256 = ?", "l.frame_index = ?"],
            [sha256, index],
            "l.id DESC",
            paging,
            LabelPublic,
            columns=labels.COLUMNS,
            convert=labels.public,
        )


@router.get("/labels")
def list_labels(
    db: Db,
    who: Viewer,
    paging: Paging,
    robot_id: int | None = None,
    run_id: str | None = None,
    sha256: Annotated[str | None, Query(pattern=SHA256_PATTERN)] = None,
    labelled_by: str | None = None,
    since: Annotated[datetime | None, Query(description="labelled at or after (ISO)")] = None,
    until: Annotated[datetime | None, Query(description="labelled before (ISO)")] = None,
    history: Annotated[
        bool, Query(description="also the labels that were replaced by a newer one")
    ] = False,
) -> Page[LabelPublic]:
    """Labels of every clip, newest first (current ones only unless ``history``): what a
    dataset export reads."""
    where, args = filters(
        ("c.robot_id = ?", robot_id),
        ("c.run_id = ?", run_id),
        ("l.sha256 = ?", sha256),
        ("l.labelled_by = ?", labelled_by),
        ("l.labelled_utc >= ?", iso_param(since)),
        ("l.labelled_utc < ?", iso_param(until)),
    )
    if not history:
        where.append("l.superseded_utc IS NULL")
    with db.read() as conn:
        return page(
            conn,
            labels.FROM,
            where,
            args,
            "l.labelled_utc DESC, l.id DESC",
            paging,
            LabelPublic,
            columns=labels.COLUMNS,
            convert=labels.public,
        )


@router.get("/robots/{robot_id}/camera-calibration")
def get_calibration(robot_id: int, db: Db, who: Viewer) -> CameraCalibration:
    """The camera the robot's frames are labelled with (``default`` when none is set)."""
    with db.read() as conn:
        robot_row(conn, robot_id)
        return calibration.current(conn, robot_id)


@router.put(
    "/robots/{robot_id}/camera-calibration", responses={422: {"description": "not a camera"}}
)
def set_calibration(robot_id: int, body: CalibrationSet, db: Db, who: Admin) -> CameraCalibration:
    """Set the robot's camera calibration (kept with who and when; the earlier ones stay in
    the table). Labels saved before keep the camera they were computed with."""
    try:
        camera = calibration.check_camera(body.camera)
    except CameraError as exc:
        raise HTTPException(422, f"camera refused: {exc}") from exc
    with db.write() as conn:
        row = robot_row(conn, robot_id)
        saved = calibration.set_calibration(conn, robot_id, camera, who.label)
        audit(conn, who, "robot.camera_calibration", f"robot:{row['name']}", **camera.to_dict())
    return saved
