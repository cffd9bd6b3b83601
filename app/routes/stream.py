"""Server-sent events for tablets: fleet status, telemetry, interventions, commands, rollouts."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from app.deps import authenticate, oauth2, require
from app.schemas.stream import Lagged, StreamMessage
from app.services.broker import TOPICS, topic_valid

router = APIRouter(tags=["stream"])
KEEPALIVE_S = 15.0  # a comment line this often keeps proxies from closing an idle stream


class EventStreamResponse(StreamingResponse):
    media_type = "text/event-stream"


def document(schema: dict[str, Any]) -> None:
    """Leave the stream's events as the oneOf of their messages: FastAPI also marks any body
    that is not JSON ``type: string``, which no event object satisfies."""
    content = schema["paths"]["/api/v1/stream"]["get"]["responses"]["200"]["content"]
    content["text/event-stream"]["schema"].pop("type", None)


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
    access_token: Annotated[
        str | None, Query(description="for EventSource, which cannot set headers")
    ] = None,
    max_events: Annotated[int | None, Query(ge=1, description="close after this many")] = None,
) -> StreamingResponse:
    """``text/event-stream``: one event per update, ``event:`` the topic, ``data:`` JSON."""
    header = await oauth2(request)
    who = await run_in_threadpool(
        authenticate, request.app.state.db, request.app.state.settings, header or access_token
    )
    require("viewer")(who)
    wanted = {t.strip() for t in topics.split(",") if t.strip()}
    bad = sorted(t for t in wanted if not topic_valid(t))
    if not wanted or bad:
        raise HTTPException(
            422,
            f"unknown topic(s) {', '.join(bad) or '(none given)'}; topics are "
            f"{', '.join(TOPICS)} or telemetry:<robot id>",
        )
    broker = request.app.state.broker
    sub = broker.subscribe(wanted)

    async def events() -> AsyncIterator[str]:
        sent = 0
        try:
            yield "retry: 2000\n: connected\n\n"
            while max_events is None or sent < max_events:
                if await request.is_disconnected():
                    return
                try:
                    topic, event = await asyncio.wait_for(sub.queue.get(), KEEPALIVE_S)
                except TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                if sub.lagged:
                    lagged = Lagged(dropped=sub.lagged).model_dump_json()
                    yield f"event: lagged\ndata: {lagged}\n\n"
                    sub.lagged = 0
                yield f"event: {topic}\ndata: {event.model_dump_json()}\n\n"
                sent += 1
        finally:
            broker.unsubscribe(sub)

    return EventStreamResponse(
        events(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
