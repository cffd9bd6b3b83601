"""The robot link: a WebSocket per robot (status and telemetry up, commands down) and an
HTTP batch endpoint for a backlog after a long outage. Frames are ``cropfollow.messages``."""

from __future__ import annotations

import asyncio
import contextlib
from datetime import UTC, datetime
from typing import Any

from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from app.db import Database
from app.deps import Robot, authenticate
from app.schemas.stream import RobotLinkEvent
from app.services import commands
from app.services.ingest import IngestResult, ingest, touch
from cropfollow.messages import (
    PROTOCOL,
    Ack,
    Batch,
    Command,
    Hello,
    LinkError,
    Welcome,
    up_adapter,
)

router = APIRouter(tags=["link"])
HELLO_TIMEOUT_S = 10.0
CLOSE_UNAUTHORISED = 4401  # WebSocket application close codes: 4000 + the HTTP status
CLOSE_FORBIDDEN = 4403
CLOSE_BAD_HELLO = 4400
CLOSE_REPLACED = 4409


def _publish(app: Any, result: IngestResult) -> None:
    for topic, data in result.published:
        app.state.broker.publish(topic, data)
    for rid in result.wake:
        app.state.links.wake(rid)


def _due_commands(db: Database, robot_id: int, resend: bool) -> list[Command]:
    """Commands to send now, read without the write lock (an e-stop must not queue behind a
    telemetry batch); they are marked sent after sending, so one sent just before a crash is
    sent again (the robot dedupes by id)."""
    with db.read() as conn:
        return [
            Command(
                id=c.id,
                name=c.name,
                args=c.args.model_dump(),
                issued_utc=datetime.fromisoformat(c.created_utc).astimezone(UTC),
            )
            for c in commands.to_send(conn, robot_id, resend)
        ]


def _mark_sent(db: Database, ids: list[str]) -> None:
    with db.write() as conn:
        for cid in ids:
            commands.set_state(conn, cid, "sent")


@router.post("/robots/{robot_id}/batch")
def batch(robot_id: int, body: Batch, request: Request, who: Robot) -> Ack:
    """Store a batch of envelopes (a backlog); same dedupe and ack as the WebSocket."""
    if who.id != robot_id:
        raise HTTPException(403, f"this key belongs to robot {who.id}, not {robot_id}")
    result = ingest(request.app.state.db, robot_id, body.messages)
    _publish(request.app, result)
    return Ack(up_to_seq=result.up_to_seq, stored=result.stored, duplicates=result.duplicates)


@router.websocket("/robots/{robot_id}/link")
async def link(ws: WebSocket, robot_id: int) -> None:
    app = ws.app
    db: Database = app.state.db
    header = ws.headers.get("authorization", "")
    credential = header[7:] if header.lower().startswith("bearer ") else ws.query_params.get("key")
    try:
        who = await run_in_threadpool(authenticate, db, app.state.settings, credential)
    except HTTPException as exc:
        await ws.close(CLOSE_UNAUTHORISED, str(exc.detail)[:120])
        return
    if who.kind != "robot" or who.id != robot_id:
        await ws.close(CLOSE_FORBIDDEN, f"this key does not belong to robot {robot_id}")
        return
    await ws.accept()
    adapter = up_adapter()
    send_lock = asyncio.Lock()

    async def send(frame: Any) -> None:
        async with send_lock:
            await ws.send_text(frame.model_dump_json())

    try:
        hello = adapter.validate_json(await asyncio.wait_for(ws.receive_text(), HELLO_TIMEOUT_S))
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
    live = app.state.links.attach(robot_id)
    stored = await run_in_threadpool(touch, db, robot_id)
    await send(Welcome(robot_id=robot_id, stored_seq=stored))
    app.state.broker.publish("fleet", RobotLinkEvent(robot_id=robot_id, link="online"))

    async def downlink() -> None:
        resend = True  # a new link: what the last one sent may never have arrived
        while not live.replaced:
            due = await run_in_threadpool(_due_commands, db, robot_id, resend)
            for cmd in due:
                await send(cmd)
            if due:
                await run_in_threadpool(_mark_sent, db, [c.id for c in due])
            resend = False
            await live.wake.wait()
            live.wake.clear()
        await ws.close(CLOSE_REPLACED, "a newer link for this robot replaced this one")

    sender = asyncio.create_task(downlink())
    try:
        while True:
            text = await ws.receive_text()
            try:
                frame = adapter.validate_json(text)
            except ValidationError as exc:
                await send(LinkError(message=f"frame refused, nothing stored: {exc}"[:2000]))
                continue
            if isinstance(frame, Hello):
                continue
            result = await run_in_threadpool(ingest, db, robot_id, frame.messages)
            await send(
                Ack(up_to_seq=result.up_to_seq, stored=result.stored, duplicates=result.duplicates)
            )
            _publish(app, result)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
        app.state.links.detach(live)
        app.state.broker.publish("fleet", RobotLinkEvent(robot_id=robot_id, link="disconnected"))
