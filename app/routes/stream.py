"""Server-sent events for tablets: fleet status, telemetry, interventions, commands, rollouts.

A stream lives only as long as its credential: it re-reads it every ``RECHECK_S`` and ends
(a last ``closed`` event saying why) once the token has expired or been revoked (sign-out, a
password change) or the user has been disabled. Browsers' EventSource cannot send a header,
so it opens the stream with a single-use ticket (``POST /stream/ticket``), never with the
bearer token in the URL."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from app.db import Database, now_utc
from app.deps import Viewer, authenticate, check_role, oauth2
from app.schemas.stream import (
    Lagged,
    StreamClosed,
    StreamMessage,
    StreamTicket,
    StreamTicketCreate,
)
from app.security import keyed_hash
from app.services.broker import TOPICS, topic_valid
from app.services.tickets import TicketError

router = APIRouter(tags=["stream"])
KEEPALIVE_S = 15.0  # a comment line this often keeps proxies from closing an idle stream
# How often an open stream re-reads its token and user: a revoked, expired or disabled
# one's stream ends within this (one indexed read per stream per second).
RECHECK_S = 1.0
URL_TOKEN_REFUSED = (
    "access_token in the URL is no longer accepted (URLs are logged): send "
    "'Authorization: Bearer <token>', or POST /api/v1/stream/ticket and open "
    "/api/v1/stream?ticket=<ticket>"
)


class EventStreamResponse(StreamingResponse):
    media_type = "text/event-stream"


def document(schema: dict[str, Any]) -> None:
    """Leave the stream's events as the oneOf of their messages: FastAPI also marks any body
    that is not JSON ``type: string``, which no event object satisfies."""
    content = schema["paths"]["/api/v1/stream"]["get"]["responses"]["200"]["content"]
    content["text/event-stream"]["schema"].pop("type", None)


def _topics(topics: str) -> set[str]:
    wanted = {t.strip() for t in topics.split(",") if t.strip()}
    bad = sorted(t for t in wanted if not topic_valid(t))
    if not wanted or bad:
        raise HTTPException(
            422,
            f"unknown topic(s) {', '.join(bad) or '(none given)'}; topics are "
            f"{', '.join(TOPICS)} or telemetry:<robot id>",
        )
    return wanted


def _unauthorised(detail: str) -> HTTPException:
    return HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})


def token_ended(db: Database, token_hash: str) -> str | None:
    """Why the access token with this keyed hash no longer opens streams; None while it does."""
    with db.read() as conn:
        row = conn.execute(
            "SELECT u.name, u.disabled, t.expires_utc FROM tokens t "
            "JOIN users u ON u.id = t.user_id WHERE t.hash = ?",
            (token_hash,),
        ).fetchone()
    if row is None:
        return "the access token was revoked (signed out, or the password changed)"
    if row["disabled"]:
        return f"user {row['name']} is disabled"
    if row["expires_utc"] <= now_utc():
        return "the access token expired; log in again at /api/v1/auth/token"
    return None


@router.post("/stream/ticket", status_code=201)
async def stream_ticket(
    body: StreamTicketCreate, request: Request, response: Response, who: Viewer
) -> StreamTicket:
    """A single-use ticket for ``/stream?ticket=…`` (what an EventSource sends instead of
    the bearer token): valid a few seconds, once, for the topics named here (or fewer)."""
    wanted = _topics(body.topics)
    state = request.app.state
    token = await oauth2(request) or ""
    try:
        ticket = state.tickets.issue(
            state.settings.secret, who.id, keyed_hash(state.settings.secret, token), wanted
        )
    except TicketError as exc:
        raise HTTPException(429, str(exc), headers={"Retry-After": "30"}) from exc
    response.headers["Cache-Control"] = "no-store"  # a credential: never kept by a cache
    return StreamTicket(ticket=ticket, expires_in_s=state.tickets.ttl_s, topics=sorted(wanted))


@router.get(
    "/stream",
    response_class=EventStreamResponse,
    responses={
        200: {
            "model": StreamMessage,
            "description": "Server-sent events. Each event's `event:` line is its topic and its "
            "`data:` line the JSON of that topic's model: this schema describes one event as "
            "`{event, data}`, one of the topics' messages.",
        }
    },
)
async def stream(
    request: Request,
    topics: Annotated[
        str, Query(description=f"comma-separated: {', '.join(TOPICS)}, telemetry:<robot id>")
    ] = "fleet",
    ticket: Annotated[
        str | None,
        Query(description="for EventSource, which cannot set headers: from POST /stream/ticket"),
    ] = None,
    access_token: Annotated[str | None, Query(include_in_schema=False)] = None,
    max_events: Annotated[int | None, Query(ge=1, description="close after this many")] = None,
) -> StreamingResponse:
    """``text/event-stream``: one event per update, ``event:`` the topic, ``data:`` JSON.
    Authenticate with ``Authorization: Bearer`` or ``?ticket=`` (``?access_token=`` is
    refused: a URL is logged)."""
    state = request.app.state
    db: Database = state.db
    secret: str = state.settings.secret
    if access_token is not None:
        raise _unauthorised(URL_TOKEN_REFUSED)
    header = await oauth2(request)
    if header or not ticket:
        who = await run_in_threadpool(authenticate, db, state.settings, header)
        check_role(who, "viewer")
        wanted = _topics(topics)
        token_hash = keyed_hash(secret, header or "")
    else:
        wanted = _topics(topics)
        try:
            grant = state.tickets.redeem(secret, ticket, wanted)
        except TicketError as exc:
            raise _unauthorised(str(exc)) from exc
        token_hash = grant.token_hash
        ended = await run_in_threadpool(token_ended, db, token_hash)
        if ended is not None:
            raise _unauthorised(f"this ticket's sign-in has ended: {ended}")
    broker = state.broker
    sub = broker.subscribe(wanted)

    async def events() -> AsyncIterator[str]:
        sent = 0
        last_out = checked = time.monotonic()
        try:
            yield "retry: 2000\n: connected\n\n"
            while max_events is None or sent < max_events:
                if await request.is_disconnected():
                    return
                now = time.monotonic()
                if now - checked >= RECHECK_S:
                    checked = now
                    ended = await run_in_threadpool(token_ended, db, token_hash)
                    if ended is not None:
                        closed = StreamClosed(reason=ended).model_dump_json()
                        yield f"event: closed\ndata: {closed}\n\n"
                        return
                if now - last_out >= KEEPALIVE_S:
                    last_out = now
                    yield ": keep-alive\n\n"
                try:
                    topic, event = await asyncio.wait_for(sub.queue.get(), RECHECK_S)
                except TimeoutError:
                    continue
                if sub.lagged:
                    lagged = Lagged(dropped=sub.lagged).model_dump_json()
                    yield f"event: lagged\ndata: {lagged}\n\n"
                    sub.lagged = 0
                yield f"event: {topic}\ndata: {event.model_dump_json()}\n\n"
                sent += 1
                last_out = time.monotonic()
        finally:
            broker.unsubscribe(sub)

    return EventStreamResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
