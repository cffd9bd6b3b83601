"""Clips: a robot's resumable upload (docs/flywheel.md), and people's list, detail, file,
frames, reason and request; the capture command (``app.services.clips``).

A frame loads with the bearer header (``fetch``) or, in an ``<img src>``, with a clip frame
ticket (``?ticket=cfl_…`` from ``POST /clips/{sha256}/frame-ticket``): never the access
token in a URL (docs/security.md), as the camera's frames."""

from __future__ import annotations

import sqlite3
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from app.db import Database, iso_param, now_utc
from app.deps import (
    Agronomist,
    Db,
    Principal,
    Robot,
    Viewer,
    audit,
    authenticate,
    check_role,
    not_found,
    oauth2,
)
from app.pagination import Page, Paging, filters, page
from app.routes.robots import issue_command
from app.routes.stream import token_ended
from app.schemas.clips import (
    SHA256_PATTERN,
    ClipBegin,
    ClipDetail,
    ClipFrame,
    ClipFrameTicket,
    ClipPublic,
    ClipReason,
    ClipReasonSet,
    ClipState,
    ClipTrigger,
    ClipUpload,
    LabelPublic,
)
from app.schemas.robots import CommandPublic
from app.security import keyed_hash
from app.services import calibration, clips, labels
from app.services.clip_tickets import ClipTicketError
from app.services.robots import robot_row
from cropfollow.messages import MAX_INT64

router = APIRouter(tags=["clips"])
Sha256 = Annotated[str, PathParam(pattern=SHA256_PATTERN, description="the clip file's, hex")]
FrameIndex = Annotated[int, PathParam(ge=0, le=MAX_INT64, description="the frame's index")]
Token = Annotated[str | None, Depends(oauth2)]
# A frame's URL names one picture forever (a clip is content-addressed): a browser keeps it.
# Private: a shared cache must not keep a farm's pictures.
IMMUTABLE = "private, max-age=31536000, immutable"
BINARY = {"schema": {"type": "string", "format": "binary"}}


def _store(request: Request) -> clips.ClipStore:
    return clips.ClipStore(request.app.state.settings.clips_root)


def _refused(exc: clips.ClipError) -> HTTPException:
    headers = {"Upload-Offset": str(exc.offset)} if exc.offset is not None else None
    return HTTPException(exc.status, str(exc), headers=headers)


def _own_clip(db: Database, who: Principal, sha256: str) -> sqlite3.Row:
    """The clip's row, if the robot ``who`` announced it; 404 / 403 otherwise."""
    with db.read() as conn:
        row = conn.execute(
            "SELECT robot_id, bytes, state FROM clips WHERE sha256 = ?", (sha256,)
        ).fetchone()
    if row is None:
        raise HTTPException(
            404, f"clip {sha256} was never announced; POST /api/v1/robots/{{id}}/clips first"
        )
    if row["robot_id"] != who.id:
        raise HTTPException(403, f"clip {sha256} belongs to robot {row['robot_id']}")
    return row


def _stored_row(db: Database, sha256: str) -> sqlite3.Row:
    with db.read() as conn:
        row = clips.get(conn, sha256)
    if row is None:
        raise not_found(f"clip {sha256}")
    return row


def _stored_file(request: Request, sha256: str) -> Path:
    """The stored clip's file; 404 for an unknown clip, 409 for one not yet uploaded."""
    row = _stored_row(request.app.state.db, sha256)
    if row["state"] != "stored":
        raise HTTPException(
            409,
            f"clip {sha256} is still uploading ({row['bytes_received']} of {row['bytes']} "
            "bytes): its frames are not here yet",
        )
    path = _store(request).stored(sha256)
    if not path.is_file():
        raise HTTPException(500, f"the stored file of clip {sha256} is missing from its folder")
    return path


# -- the robot's upload ----------------------------------------------------------------------


@router.post(
    "/robots/{robot_id}/clips",
    status_code=201,
    responses={
        200: {"model": ClipUpload, "description": "a clip already begun (or stored)"},
        409: {"description": "the hash is another robot's clip, or was begun with another size"},
        413: {"description": "over CROPFOLLOW_MAX_CLIP_BYTES"},
    },
)
def begin_clip(
    robot_id: int, body: ClipBegin, request: Request, response: Response, who: Robot
) -> ClipUpload:
    """Announce a clip before sending it (docs/flywheel.md): 201 for a new one (send from
    offset 0), 200 with the offset held for one begun, 200 ``complete`` for one stored.
    ``requested``: a person asked for it; send it first."""
    if who.id != robot_id:
        raise HTTPException(403, f"this key belongs to robot {who.id}, not {robot_id}")
    settings = request.app.state.settings
    if body.bytes > settings.max_clip_bytes:
        raise HTTPException(
            413,
            f"a clip may be at most {settings.max_clip_bytes} bytes (CROPFOLLOW_MAX_CLIP_BYTES); "
            f"this one is {body.bytes}: keep shorter clips or smaller frames",
        )
    if body.meta.robot_id is not None and body.meta.robot_id != robot_id:
        raise HTTPException(
            422, f"meta names robot {body.meta.robot_id}, but robot {robot_id} sent it"
        )
    db: Database = request.app.state.db
    try:
        with db.write() as conn:
            created = clips.begin(conn, robot_id, body.sha256, body.bytes, body.meta)
            row = clips.get(conn, body.sha256)
    except clips.ClipError as exc:
        raise _refused(exc) from exc
    if not created:
        response.status_code = 200
    stored = row["state"] == "stored"
    return ClipUpload(
        sha256=body.sha256,
        bytes=row["bytes"],
        offset=row["bytes"] if stored else _store(request).held(body.sha256),
        complete=stored,
        requested=bool(row["requested"]),
    )


def _append(request: Request, who: Principal, sha256: str, offset: int, chunk: bytes) -> int:
    """Write a chunk at ``offset``; verify and store the clip at its last byte. Returns the
    bytes held; ClipError (409 with the offset held, 413, 422) when refused."""
    state = request.app.state
    db: Database = state.db
    store = _store(request)
    with state.clip_uploads.of(sha256):
        row = _own_clip(db, who, sha256)
        size = row["bytes"]
        if row["state"] == "stored":
            raise clips.ClipError(
                f"clip {sha256} is already stored: nothing more to send", 409, offset=size
            )
        held = store.held(sha256)
        if held > size:  # not a prefix of this clip: start again
            store.discard(sha256)
            held = 0
        if offset != held:
            raise clips.ClipError(
                f"Upload-Offset {offset} is not the {held} bytes held; resume from {held}",
                409,
                offset=held,
            )
        if held + len(chunk) > size:
            raise clips.ClipError(
                f"this chunk of {len(chunk)} bytes at offset {offset} goes past the clip's "
                f"{size} bytes; nothing written",
                413,
            )
        if chunk:
            held = store.append(sha256, offset, chunk)
        if held < size:
            with db.write() as conn:
                clips.mark_received(conn, sha256, held)
            return held
        try:
            clip = clips.verify(store.partial(sha256), sha256, who.id)
        except clips.ClipError as exc:
            store.discard(sha256)
            with db.write() as conn:
                clips.mark_refused(conn, sha256, who.id, str(exc))
            raise clips.ClipError(
                f"clip refused: {exc}. The bytes received are discarded: send the clip again "
                "from offset 0 once it is fixed",
                422,
            ) from exc
        store.promote(sha256)  # on disk, complete, before the row says stored
        with db.write() as conn:
            clips.mark_stored(conn, sha256, clip)
        return held


@router.patch(
    "/clips/{sha256}",
    status_code=204,
    response_class=Response,
    openapi_extra={
        "requestBody": {"required": True, "content": {"application/octet-stream": BINARY}}
    },
    responses={
        204: {"description": "stored; the header Upload-Offset is the bytes now held"},
        409: {"description": "Upload-Offset is not what the server holds (header: what it does)"},
        413: {"description": "a chunk over 1 MiB, or past the clip's size"},
        422: {"description": "the last chunk completed a clip that is refused (the reason)"},
    },
)
async def upload_chunk(
    sha256: Sha256,
    request: Request,
    who: Robot,
    upload_offset: Annotated[
        int, Header(ge=0, le=MAX_INT64, description="where this chunk goes: the bytes held")
    ],
) -> Response:
    """A chunk of the clip (at most 1 MiB) at ``Upload-Offset``; at the last byte the clip is
    verified and stored, or refused with 422 saying why and discarded."""
    chunk = await request.body()  # app.limits: at most clips.MAX_CHUNK_BYTES
    try:
        held = await run_in_threadpool(_append, request, who, sha256, upload_offset, chunk)
    except clips.ClipError as exc:
        raise _refused(exc) from exc
    return Response(status_code=204, headers={"Upload-Offset": str(held)})


@router.head(
    "/clips/{sha256}",
    response_class=Response,
    responses={
        200: {
            "description": "no body; headers Upload-Offset (the bytes held; the clip's size "
            "once stored) and Upload-Length (the clip's size)",
            "content": {},  # a HEAD answer has none
        },
        404: {"description": "the clip was never announced: POST it"},
    },
)
def upload_state(sha256: Sha256, request: Request, who: Robot) -> Response:
    """What the server holds of the robot's clip: ``Upload-Offset`` (its size once stored)."""
    row = _own_clip(request.app.state.db, who, sha256)
    held = row["bytes"] if row["state"] == "stored" else _store(request).held(sha256)
    return Response(headers={"Upload-Offset": str(held), "Upload-Length": str(row["bytes"])})


# -- people ----------------------------------------------------------------------------------


@router.get("/clips")
def list_clips(
    db: Db,
    who: Viewer,
    paging: Paging,
    robot_id: int | None = None,
    run_id: str | None = None,
    trigger: ClipTrigger | None = None,
    model_version: str | None = None,
    state: ClipState | None = None,
    reason: ClipReason | None = None,
    intervention_id: int | None = None,
    labelled: Annotated[
        bool | None, Query(description="true: with a labelled frame; false: none labelled")
    ] = None,
    requested: bool | None = None,
    since: Annotated[datetime | None, Query(description="announced at or after (ISO)")] = None,
    until: Annotated[datetime | None, Query(description="announced before (ISO)")] = None,
) -> Page[ClipPublic]:
    """Clips, newest first."""
    where, args = filters(
        ("robot_id = ?", robot_id),
        ("run_id = ?", run_id),
        ("trigger = ?", trigger),
        ("model_version = ?", model_version),
        ("state = ?", state),
        ("reason = ?", reason),
        ("intervention_id = ?", intervention_id),
        ("requested = ?", None if requested is None else int(requested)),
        ("created_utc >= ?", iso_param(since)),
        ("created_utc < ?", iso_param(until)),
    )
    if labelled is not None:
        where.append(
            f"{'' if labelled else 'NOT '}EXISTS (SELECT 1 FROM clip_labels l WHERE "
            "l.sha256 = clips.sha256 AND l.superseded_utc IS NULL)"
        )
    with db.read() as conn:
        return page(
            conn,
            "clips",
            where,
            args,
            "created_utc DESC, sha256",
            paging,
            ClipPublic,
            columns=clips.COLUMNS,
            convert=clips.public,
        )


@router.get("/clips/{sha256}")
def get_clip(sha256: Sha256, request: Request, who: Viewer) -> ClipDetail:
    """A clip: its row, clip.json's camera and frames (each with its image URL), the current
    label of each labelled frame, and the camera labels are computed with now."""
    db: Database = request.app.state.db
    with db.read() as conn:
        row = clips.get(conn, sha256)
        if row is None:
            raise not_found(f"clip {sha256}")
        current = labels.current_of_clip(conn, sha256)
        camera_now = calibration.current(conn, row["robot_id"])
    frames: list[ClipFrame] = []
    camera = None
    if row["state"] == "stored":
        clip = clips.read_clip(_stored_file(request, sha256))
        camera = clip.camera
        done = {label["frame_index"] for label in current}
        frames = [
            ClipFrame(
                **f.model_dump(),
                url=clips.frame_url(sha256, f.index),
                labelled=f.index in done,
            )
            for f in clip.frames
        ]
    return ClipDetail(
        **clips.public(row),
        camera=camera,
        calibration=camera_now,
        frames=frames,
        labels=[LabelPublic(**label) for label in current],
    )


@router.get(
    "/clips/{sha256}/download",
    response_class=FileResponse,
    responses={
        200: {"description": "the .cfclip file (206 with a Range header)", "content": {
            "application/octet-stream": BINARY}},
        409: {"description": "the clip is still uploading"},
    },
)  # fmt: skip
def download_clip(sha256: Sha256, request: Request, who: Viewer) -> FileResponse:
    """The clip file (a ZIP: clip.json and frames/, docs/flywheel.md); HTTP Range works."""
    return FileResponse(
        _stored_file(request, sha256),
        media_type="application/octet-stream",
        filename=f"{sha256}{clips.CLIP_SUFFIX}",
        headers={"ETag": f'"{sha256}"'},
    )


@router.post("/clips/{sha256}/frame-ticket", status_code=201)
def frame_ticket(sha256: Sha256, request: Request, who: Viewer, token: Token) -> ClipFrameTicket:
    """A ticket for ``<img src="{frame url}?ticket=…">`` of this clip's frames (an <img>
    cannot send the Authorization header; an access token never goes in a URL)."""
    state = request.app.state
    _stored_row(state.db, sha256)
    secret = state.settings.secret
    try:
        ticket = state.clip_tickets.issue(secret, who.id, keyed_hash(secret, token or ""), sha256)
    except ClipTicketError as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": "60"}) from exc
    return ClipFrameTicket(sha256=sha256, ticket=ticket, expires_in_s=state.clip_tickets.ttl_s)


async def _frame_reader(
    request: Request,
    header: Token,
    ticket: Annotated[
        str | None,
        Query(description="a clip frame ticket, for an <img> (which cannot send a header)"),
    ] = None,
) -> None:
    """401 / 403 unless the header is a viewer's (or better) or the ticket opens this clip's
    frames and its sign-in still holds. A dependency, so that it answers before the path is
    validated (as every other route's credential check does)."""
    state = request.app.state
    if header or not ticket:
        await run_in_threadpool(_header_viewer, state, header)
        return
    sha256 = str(request.path_params.get("sha256", ""))
    try:
        grant = state.clip_tickets.check(state.settings.secret, ticket, sha256)
    except ClipTicketError as exc:
        raise HTTPException(401, str(exc), headers={"WWW-Authenticate": "Bearer"}) from exc
    ended = await run_in_threadpool(token_ended, state.db, grant.token_hash)
    if ended is not None:
        raise HTTPException(
            401, f"this ticket's sign-in has ended: {ended}", headers={"WWW-Authenticate": "Bearer"}
        )


def _header_viewer(state: Any, header: str | None) -> None:
    check_role(authenticate(state.db, state.settings, header), "viewer")


@router.get(
    "/clips/{sha256}/frames/{index}.jpg",
    response_class=Response,
    dependencies=[Depends(_frame_reader)],
    responses={
        200: {"description": "the frame (immutable: a clip never changes)",
              "content": {"image/jpeg": BINARY}},
        404: {"description": "no such clip or frame"},
        409: {"description": "the clip is still uploading"},
    },
)  # fmt: skip
def clip_frame(sha256: Sha256, index: FrameIndex, request: Request) -> Response:
    """One frame of a stored clip as a JPEG. Authenticate with ``Authorization: Bearer`` or
    ``?ticket=`` from ``POST /clips/{sha256}/frame-ticket``."""
    jpeg = clips.frame_jpeg(_stored_file(request, sha256), index)
    if jpeg is None:
        raise HTTPException(404, f"clip {sha256} has no frame {index}")
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": IMMUTABLE})


@router.put("/clips/{sha256}/reason")
def set_reason(sha256: Sha256, body: ClipReasonSet, db: Db, who: Agronomist) -> ClipPublic:
    """Why the robot needed help, as the person sees it in the frames (null clears it)."""
    with db.write() as conn:
        if clips.get(conn, sha256) is None:
            raise not_found(f"clip {sha256}")
        by, at = (who.label, now_utc()) if body.reason is not None else (None, None)
        conn.execute(
            "UPDATE clips SET reason = ?, reason_by = ?, reason_utc = ?, updated_utc = ? "
            "WHERE sha256 = ?",
            (body.reason, by, at, now_utc(), sha256),
        )
        audit(conn, who, "clip.reason", f"clip:{sha256}", reason=body.reason)
        return ClipPublic(**clips.public(clips.get(conn, sha256)))


@router.post("/clips/{sha256}/request")
def request_clip(sha256: Sha256, db: Db, who: Agronomist) -> ClipPublic:
    """Ask for a clip the robot has announced but not sent: its next POST for it answers
    ``requested: true``, and the robot sends it first, even during a row."""
    with db.write() as conn:
        row = clips.get(conn, sha256)
        if row is None:
            raise not_found(f"clip {sha256}")
        if not row["requested"]:
            now = now_utc()
            conn.execute(
                "UPDATE clips SET requested = 1, requested_by = ?, requested_utc = ?, "
                "updated_utc = ? WHERE sha256 = ?",
                (who.label, now, now, sha256),
            )
            audit(conn, who, "clip.request", f"clip:{sha256}")
        return ClipPublic(**clips.public(clips.get(conn, sha256)))


@router.post(
    "/robots/{robot_id}/capture",
    status_code=201,
    responses={409: {"description": "the robot is not connected"}},
)
def capture(robot_id: int, request: Request, db: Db, who: Agronomist) -> CommandPublic:
    """Ask the robot to keep a clip now (``capture_clip``; trigger ``capture``): the seconds
    before and after this moment. Refused (409) while the robot is offline: by the time a
    queued capture arrived its moment would be gone."""
    with db.read() as conn:
        robot_row(conn, robot_id)  # 404 for an unknown robot
    if not request.app.state.links.connected(robot_id):
        raise HTTPException(
            409,
            f"robot {robot_id} is not connected: a capture keeps the robot's last seconds, so "
            "it is sent only while the robot is online",
        )
    return issue_command(request, db, who, robot_id, "capture_clip")
