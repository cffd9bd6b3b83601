"""Request-body limits per route, enforced before a body is read.

An ASGI middleware (after Starlette's ``RequestBodyLimitMiddleware``, with the route's own
limit and an answer that says it): a ``Content-Length`` over the route's limit is answered
413 without reading a byte of the body, and a body without one (chunked, streamed) is
counted as it arrives and refused with 413 at the limit, so no route ever holds more than
its limit in memory. WebSockets are not touched: their frames are bounded by uvicorn's
``ws_max_size`` (``cropfollow.messages.MAX_FRAME_BYTES``).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.services.clips import MAX_CHUNK_BYTES
from cropfollow.messages import MAX_BATCH, MAX_BATCH_BYTES

# Every JSON route and the login form: the largest real body is a field's rows as GeoJSON
# (app.schemas.base.MAX_GEOJSON_BYTES, ~250 KB for 1,000 rows); everything else is < 10 KB.
MAX_JSON_BODY_BYTES = 1024 * 1024


@dataclass(frozen=True)
class BodyLimit:
    max_bytes: int
    fix: str  # how a client stays within it


def _upload_limit(scope: Scope) -> BodyLimit:
    settings = scope["app"].state.settings
    return BodyLimit(
        settings.max_upload_bytes,
        "a model package is at most CROPFOLLOW_MAX_UPLOAD_BYTES; raise that setting on the "
        "server for a larger network",
    )


# (method, path) → its limit; the first match wins, anything else is a JSON route.
ROUTE_LIMITS: tuple[tuple[str, re.Pattern[str], Callable[[Scope], BodyLimit]], ...] = (
    ("POST", re.compile(r"^/api/v1/models/?$"), _upload_limit),
    (
        "PATCH",
        re.compile(r"^/api/v1/clips/[^/]+/?$"),
        lambda _scope: BodyLimit(
            MAX_CHUNK_BYTES,
            "send a clip in chunks of at most 1 MiB, each at the Upload-Offset the server "
            "answered (docs/flywheel.md)",
        ),
    ),
    (
        "POST",
        re.compile(r"^/api/v1/robots/[^/]+/batch/?$"),
        lambda _scope: BodyLimit(
            MAX_BATCH_BYTES,
            f"send the backlog in batches of at most {MAX_BATCH} envelopes "
            "(cropfollow.messages.MAX_BATCH_BYTES)",
        ),
    ),
)
JSON_LIMIT = BodyLimit(
    MAX_JSON_BODY_BYTES, "a JSON request body is at most 1 MiB; send less (app.limits)"
)


def limit_for(scope: Scope) -> BodyLimit:
    for method, path, limit in ROUTE_LIMITS:
        if scope["method"] == method and path.match(scope["path"]):
            return limit(scope)
    return JSON_LIMIT


class _BodyTooLargeError(Exception):
    """Raised from ``receive`` once a body passes its limit; answered 413 below."""


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = limit_for(scope)
        declared = _content_length(scope)
        if declared is not None and declared > limit.max_bytes:
            # refused on the headers alone: the body is never read
            await _refuse(send, limit, f"{declared} bytes")
            return
        seen, over, started = 0, False, False

        async def counted() -> Message:
            nonlocal seen, over
            if over:
                raise _BodyTooLargeError
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit.max_bytes:
                    over = True
                    raise _BodyTooLargeError
            return message

        async def guarded(message: Message) -> None:
            nonlocal started
            if over:
                # the route caught _BodyTooLargeError (FastAPI turns a failed body read into 400):
                # the answer is still 413, once
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await _refuse(send, limit, "sent without a Content-Length")
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, guarded)
        except _BodyTooLargeError:
            if not started:
                await _refuse(send, limit, "sent without a Content-Length")
        except Exception:
            if not over:
                raise
            if not started:  # _BodyTooLargeError inside another exception (a task group)
                await _refuse(send, limit, "sent without a Content-Length")


def _content_length(scope: Scope) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # the server (h11, httptools) refuses a malformed one itself
    return None


async def _refuse(send: Send, limit: BodyLimit, size: str) -> None:
    detail = f"the request body ({size}) is over this route's limit of {limit.max_bytes} bytes"
    body = json.dumps({"detail": f"{detail}: {limit.fix}"}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),  # the unread rest of the body is not waited for
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def finite(value: Any) -> Any:
    """``value`` with every NaN or infinity (nested in lists and dicts) as its name, a string:
    what an error answer may echo of a refused input and still be JSON (RFC 8259 §6)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value
