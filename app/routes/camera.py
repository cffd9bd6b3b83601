"""A robot's camera preview for tablets: watch it (the robot sends ~1 Hz previews while
watched) and load its frames from immutable URLs (``app.services.previews``).

An ``<img src>`` cannot send the Authorization header and a URL must never carry the access
token (docs/security.md): a frame loads with the header (``fetch``) or with the watch's frame
ticket, ``?ticket=cfc_…`` (for that robot's frames only, a minute, ended with its sign-in)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response

from app.db import Database
from app.deps import Viewer, authenticate, check_role, oauth2
from app.routes.stream import token_ended
from app.schemas.camera import CameraWatch
from app.security import keyed_hash
from app.services.previews import RENEW_S, Previews, TicketRefusedError
from app.services.robots import robot_row

router = APIRouter(tags=["camera"])
# A frame's URL names one picture forever: a browser keeps it and never asks again. Private:
# a shared cache must not keep a farm's pictures.
IMMUTABLE = "private, max-age=31536000, immutable"
Token = Annotated[str | None, Depends(oauth2)]


def _robot_exists(db: Database, robot_id: int) -> None:
    with db.read() as conn:
        robot_row(conn, robot_id)  # RobotNotFoundError: 404 (app.main)


@router.post(
    "/robots/{robot_id}/camera/watch",
    responses={409: {"description": "the robot is not connected: it cannot send previews"}},
)
def watch(robot_id: int, request: Request, who: Viewer, token: Token) -> CameraWatch:
    """Watch the robot's camera for a few seconds (renew after ``renew_after_s`` while the
    screen is open): the server asks the robot for previews, announces each on the stream's
    ``camera`` topic, and answers a frame ticket for ``<img src="{url}?ticket=…">``."""
    state = request.app.state
    previews: Previews = state.previews
    _robot_exists(state.db, robot_id)
    if not state.links.connected(robot_id):
        raise HTTPException(
            409,
            f"robot {robot_id} is not connected, so it cannot send camera previews; watch "
            "again once it is online (the fleet stream's link event says when)",
        )
    secret = state.settings.secret
    token_hash = keyed_hash(secret, token or "")
    until_s = previews.watch(robot_id, token_hash)
    try:
        ticket = previews.tickets.issue(secret, who.id, token_hash, robot_id)
    except TicketRefusedError as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": "60"}) from exc
    left_s = max(0.0, until_s - previews.clock())
    latest = previews.latest(robot_id)
    return CameraWatch(
        robot_id=robot_id,
        expires_in_s=round(left_s, 3),
        expires_utc=(datetime.now(UTC) + timedelta(seconds=left_s)).isoformat(),
        renew_after_s=RENEW_S,
        max_hz=previews.max_hz,
        ticket=ticket,
        ticket_expires_in_s=previews.tickets.ttl_s,
        latest=latest.public() if latest is not None else None,
    )


def _viewer(request: Request, robot_id: int, header: str | None, ticket: str | None) -> None:
    """401 / 403 unless the header is a viewer's (or better) or the ticket opens this
    robot's frames and its sign-in still holds."""
    state = request.app.state
    if header or not ticket:
        check_role(authenticate(state.db, state.settings, header), "viewer")
        return
    try:
        grant = state.previews.tickets.check(state.settings.secret, ticket, robot_id)
    except TicketRefusedError as exc:
        raise HTTPException(401, str(exc), headers={"WWW-Authenticate": "Bearer"}) from exc
    ended = token_ended(state.db, grant.token_hash)
    if ended is not None:
        raise HTTPException(
            401, f"this ticket's sign-in has ended: {ended}", headers={"WWW-Authenticate": "Bearer"}
        )


@router.get(
    "/robots/{robot_id}/camera/{seq}.jpg",
    response_class=Response,
    responses={
        200: {
            "description": "The frame (immutable: a URL names one picture forever)",
            "content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}},
        },
        404: {"description": "the frame is gone (only the last few are kept) or never was"},
    },
)
def camera_frame(
    robot_id: int,
    seq: int,
    request: Request,
    header: Token,
    ticket: Annotated[
        str | None,
        Query(description="a watch's frame ticket, for an <img> (which cannot send a header)"),
    ] = None,
) -> Response:
    """One of the robot's last few camera previews, as a JPEG. Authenticate with
    ``Authorization: Bearer`` or ``?ticket=`` from ``POST …/camera/watch``."""
    _viewer(request, robot_id, header, ticket)
    previews: Previews = request.app.state.previews
    frame = previews.frame(robot_id, seq)
    if frame is None:
        _robot_exists(request.app.state.db, robot_id)
        latest = previews.latest(robot_id)
        now = f"; the latest is {latest.url}" if latest is not None else ""
        raise HTTPException(
            404,
            f"frame {seq} of robot {robot_id} is gone or never was: the server keeps only the "
            f"last {previews.kept} previews, in memory{now}",
            headers={"Cache-Control": "no-store"},
        )
    return Response(frame.jpeg, media_type="image/jpeg", headers={"Cache-Control": IMMUTABLE})
