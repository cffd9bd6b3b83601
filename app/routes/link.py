"""The robot link: a WebSocket per robot (status and telemetry up, commands down) and an
HTTP batch endpoint for a backlog after a long outage. Frames are ``cropfollow.messages``.

A link lives only as long as its key: a new key or a disabled robot closes it at once
(``Links.revoke``, called by the robots routes; 4401 / 4403), every batch re-checks the key
in the transaction that stores it, and an idle link re-reads it every ``RECHECK_S``.

Camera previews ride the same link (``app.services.previews``): a lease goes down while a
tablet watches the robot (and ttl 0 once nobody does), each ``Preview`` that comes up is
answered with a ``PreviewAck`` whether kept or dropped (so the robot may send the next), and
a kept one is announced on the stream's ``camera`` topic. A dropped one gets an error frame
saying why; the link stays up."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Coroutine
from typing import Any

from anyio import to_thread
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.routing import APIRoute
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from app.config import Settings
from app.db import Database
from app.deps import Principal, Robot, authenticate, robot_only
from app.schemas.stream import RobotLinkEvent
from app.security import keyed_hash
from app.services import commands
from app.services.ingest import (
    LEGACY_OUTBOX,
    IngestResult,
    RevokedError,
    Sender,
    ingest,
    touch,
)
from app.services.links import (
    CLOSE_BAD_HELLO,
    CLOSE_FORBIDDEN,
    CLOSE_UNAUTHORISED,
    RECHECK_S,
    Closing,
    LiveLink,
)
from app.services.previews import PreviewRefusedError, Previews
from app.services.robots import revoked
from cropfollow.messages import (
    PROTOCOL,
    Ack,
    Batch,
    Command,
    Hello,
    LinkError,
    Preview,
    PreviewAck,
    Welcome,
    up_adapter,
)

router = APIRouter(tags=["link"])
HELLO_TIMEOUT_S = 10.0
MAX_ERROR_CHARS = 2000  # an error frame's message: the first validation errors, not all


def bearer(authorization: str | None) -> str | None:
    """The credential of an ``Authorization: Bearer …`` header, if there is one."""
    if authorization and authorization[:7].lower() == "bearer ":
        return authorization[7:]
    return None


def _publish(app: Any, result: IngestResult) -> None:
    for topic, data in result.published:
        app.state.broker.publish(topic, data)
    for rid in result.wake:
        app.state.links.wake(rid)


def _due_commands(db: Database, sender: Sender, resend: bool) -> list[Command] | Closing:
    """Commands to send now, read without the write lock (an e-stop must not queue behind a
    telemetry batch); they are marked sent after sending, so one sent just before a crash is
    sent again (the robot dedupes by id). The key is re-read first: a revoked link gets a
    Closing, not commands."""
    with db.read() as conn:
        closing = revoked(conn, sender.robot_id, sender.key_hash)
        if closing is not None:
            return closing
        return [commands.wire(c) for c in commands.to_send(conn, sender.robot_id, resend)]


def _mark_sent(db: Database, ids: list[str], urgent: bool = False) -> None:
    with db.write(urgent=urgent) as conn:  # an e-stop's mark: the writer's fast lane
        for cid in ids:
            commands.set_state(conn, cid, "sent")


def _robot_of(db: Database, settings: Settings, credential: str | None, robot_id: int) -> Principal:
    """The robot the credential is, if it is ``robot_id``; 401 / 403 as the route's own
    dependency answers."""
    who = robot_only(authenticate(db, settings, credential))
    if who.id != robot_id:
        raise HTTPException(403, f"this key belongs to robot {who.id}, not {robot_id}")
    return who


class CredentialsFirstRoute(APIRoute):
    """A route whose robot key is checked before FastAPI reads and parses the body, so an
    anonymous client cannot make the server read megabytes before its 401 (a body over
    messages.MAX_BATCH_BYTES is refused with 413 before that, by app.limits)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def credentials_first(request: Request) -> Response:
            state = request.app.state
            robot_id = request.path_params.get("robot_id")
            credential = bearer(request.headers.get("authorization"))
            try:
                rid = int(robot_id)
            except (TypeError, ValueError):
                return await handler(request)  # FastAPI answers the bad path with its 422
            await run_in_threadpool(_robot_of, state.db, state.settings, credential, rid)
            return await handler(request)

        return credentials_first


def batch(robot_id: int, body: Batch, request: Request, _who: Robot) -> Ack:
    """Store a batch of envelopes (a backlog); same dedupe and ack as the WebSocket.

    The key (and that it is this robot's) is checked before the body is read
    (CredentialsFirstRoute); a body over messages.MAX_BATCH_BYTES is refused with 413
    (app.limits). ``outbox_id`` names the outbox the sequence numbers belong to (as the
    link's hello does); without it they are the robot's legacy outbox's. ``_who`` declares
    the credential (OpenAPI's security) that CredentialsFirstRoute has already checked."""
    credential = bearer(request.headers.get("authorization")) or ""
    sender = Sender(
        robot_id,
        keyed_hash(request.app.state.settings.secret, credential),
        body.outbox_id or LEGACY_OUTBOX,
    )
    try:
        result = ingest(request.app.state.db, sender, body.messages)
    except RevokedError as exc:
        raise HTTPException(
            401, f"nothing stored: {exc}", headers={"WWW-Authenticate": "Bearer"}
        ) from exc
    _publish(request.app, result)
    return Ack(up_to_seq=result.up_to_seq, stored=result.stored, duplicates=result.duplicates)


router.add_api_route(
    "/robots/{robot_id}/batch",
    batch,
    methods=["POST"],
    route_class_override=CredentialsFirstRoute,
)


async def _receive_text(ws: WebSocket) -> str | None:
    """The next text frame; None for a binary frame (which this protocol does not use);
    WebSocketDisconnect when the robot has gone."""
    message = await ws.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000), message.get("reason"))
    text = message.get("text")
    return text if text is not None else None


BINARY_REFUSED = (
    "frame refused, nothing stored: a binary frame; send each frame as JSON in a text frame "
    "(cropfollow.messages)"
)


@router.websocket("/robots/{robot_id}/link")
async def link(ws: WebSocket, robot_id: int) -> None:
    app = ws.app
    db: Database = app.state.db
    settings: Settings = app.state.settings
    # the header is preferred; ?key= is kept for clients that cannot set one (log lines
    # mask it: app.redaction)
    credential = bearer(ws.headers.get("authorization")) or ws.query_params.get("key")
    try:
        who = await run_in_threadpool(authenticate, db, settings, credential)
    except HTTPException as exc:
        await ws.close(CLOSE_UNAUTHORISED, str(exc.detail)[:120])
        return
    if who.kind != "robot" or who.id != robot_id:
        await ws.close(CLOSE_FORBIDDEN, f"this key does not belong to robot {robot_id}")
        return
    await ws.accept()
    adapter = up_adapter()
    send_lock = asyncio.Lock()
    live: LiveLink | None = None

    async def send(frame: Any) -> None:
        async with send_lock:
            if live is not None and live.closing is not None:
                return  # revoked or replaced: nothing more goes down this link
            await ws.send_text(frame.model_dump_json())

    async def close(closing: Closing) -> None:
        with contextlib.suppress(Exception):
            async with send_lock:
                await ws.close(closing.code, closing.reason)

    try:
        text = await asyncio.wait_for(_receive_text(ws), HELLO_TIMEOUT_S)
        hello = adapter.validate_json(text if text is not None else "binary frame")
    except (TimeoutError, ValidationError, WebSocketDisconnect) as exc:
        with contextlib.suppress(Exception):
            await send(LinkError(message=f"expected a hello frame first: {exc}"[:500]))
            await ws.close(CLOSE_BAD_HELLO)
        return
    if not isinstance(hello, Hello) or hello.protocol != PROTOCOL:
        await send(
            LinkError(message=f"this server speaks protocol {PROTOCOL}; send a hello with it")
        )
        await ws.close(CLOSE_BAD_HELLO)
        return
    sender = Sender(
        robot_id, keyed_hash(settings.secret, credential or ""), hello.outbox_id or LEGACY_OUTBOX
    )
    live = app.state.links.attach(robot_id)
    try:
        stored = await to_thread.run_sync(touch, db, sender, limiter=app.state.link_writers)
    except RevokedError as exc:  # revoked between the handshake and the hello
        app.state.links.detach(live)
        await close(exc.closing)
        return
    await send(Welcome(robot_id=robot_id, stored_seq=stored))
    app.state.broker.publish("fleet", RobotLinkEvent(robot_id=robot_id, link="online"))

    async def downlink() -> None:
        assert live is not None
        resend = True  # a new link: what the last one sent may never have arrived
        pushed: set[str] = set()  # sent from live.urgent: a read that still finds them skips them
        while live.closing is None:
            live.wake.clear()  # before reading: a wake-up while reading is kept for the wait
            urgent, live.urgent = live.urgent, []
            for cmd in urgent:  # an e-stop goes down before the database is read again
                await send(cmd)
                pushed.add(cmd.id)
            if urgent and live.closing is None:
                # marked before the read: a command queued after the e-stop cannot reach the
                # robot while the e-stop still reads queued
                ids = [c.id for c in urgent]
                await to_thread.run_sync(_mark_sent, db, ids, True, limiter=app.state.link_writers)
            due = await run_in_threadpool(_due_commands, db, sender, resend)
            if isinstance(due, Closing):
                app.state.links.revoke(robot_id, due.code, due.reason)
                break
            due = [c for c in due if c.id not in pushed]
            for cmd in due:
                await send(cmd)
            sent = [c.id for c in due]
            if sent and live.closing is None:
                await to_thread.run_sync(_mark_sent, db, sent, limiter=app.state.link_writers)
            resend = False
            if live.urgent:
                continue  # another arrived while this one was being sent
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(live.wake.wait(), RECHECK_S)
        if live.closing is not None:
            await close(live.closing)

    previews: Previews = app.state.previews
    lease = previews.link_lease()

    async def leases() -> None:
        """The robot's preview lease: sent when it gains a watcher or a renewal moves its
        end, ttl 0 once the last watch has lapsed."""
        assert live is not None
        while live.closing is None:
            live.previews.clear()  # before reading: a watch while reading is kept for the wait
            now_s = previews.clock()
            due = lease.due(previews.watched_until(robot_id), now_s)
            if due is not None:
                await send(due)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(live.previews.wait(), lease.wait_s(previews.clock()))

    async def take_preview(frame: Preview) -> None:
        try:
            kept = previews.accept(robot_id, frame, lease.holds(previews.clock()))
        except PreviewRefusedError as exc:
            await send(PreviewAck(seq=frame.seq))
            await send(LinkError(message=str(exc)))
            return
        await send(PreviewAck(seq=frame.seq))
        app.state.broker.publish("camera", kept.public())

    sender_task = asyncio.create_task(downlink())
    lease_task = asyncio.create_task(leases())
    try:
        while True:
            text = await _receive_text(ws)
            if live.closing is not None:
                break
            if text is None:
                await send(LinkError(message=BINARY_REFUSED))
                continue
            try:
                frame = adapter.validate_json(text)
            except ValidationError as exc:
                message = f"frame refused, nothing stored: {exc}"
                await send(LinkError(message=message[:MAX_ERROR_CHARS]))
                continue
            if isinstance(frame, Hello):
                continue
            if isinstance(frame, Preview):
                await take_preview(frame)
                continue
            if frame.outbox_id is not None and frame.outbox_id != sender.outbox_id:
                await send(
                    LinkError(
                        message="frame refused, nothing stored: the batch names outbox "
                        f"{frame.outbox_id!r} but this link's hello named "
                        f"{sender.outbox_id!r}; one link carries one outbox"
                    )
                )
                continue
            try:
                result = await to_thread.run_sync(
                    ingest, db, sender, frame.messages, limiter=app.state.link_writers
                )
            except RevokedError as exc:
                app.state.links.revoke(robot_id, exc.closing.code, exc.closing.reason)
                break
            await send(
                Ack(up_to_seq=result.up_to_seq, stored=result.stored, duplicates=result.duplicates)
            )
            _publish(app, result)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        if live.closing is not None:  # the downlink closes it; wait for that
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(sender_task, 5.0)
        for task in (sender_task, lease_task):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        app.state.links.detach(live)
        app.state.broker.publish("fleet", RobotLinkEvent(robot_id=robot_id, link="disconnected"))
