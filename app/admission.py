"""Admission of anonymous logins before the application sees them.

A login is the one route anyone may call, and the most expensive one (a password hash). A
flood of them, each answered 429 by the route, still fills the server's one event loop with
form parsing, dependencies and error answers, and an e-stop POST waits its turn among them
(`cropfollow bench ingest --login-flood 40`: e-stop p99 440–590 ms without this, docs/security.md).
This ASGI middleware counts the logins in flight per client address and in all, and refuses one
over either cap from the request line alone: no body read, no routing.

A refused login is answered only after its Retry-After has passed (a tarpit). Answered at once,
a client that retries on the answer came back ~300 times a second and the e-stop p99 stayed at
308–348 ms; held, each flooding connection costs one sleeping coroutine and asks once a second.
At most ``HELD_MAX`` are held; past that they are answered at once, as before (the server's
memory stays bounded, and an attacker with that many connections is a volumetric flood, which
docs/security.md says the server does not promise to absorb).
"""

from __future__ import annotations

import asyncio
import json
from collections import Counter

from starlette.types import ASGIApp, Receive, Scope, Send

LOGIN_PATH = "/api/v1/auth/token"
# In flight at once: a person signs in one request at a time; a tablet retrying twice is fine.
LOGINS_PER_ADDRESS = 2
# All addresses together: a few hash slots' worth waiting (app/services/logins.py, 0.5 s each).
LOGINS_IN_ALL = 8
RETRY_AFTER_S = 1
# Refused logins held until their Retry-After before the 429: a few KiB each (one coroutine).
HELD_MAX = 512


class LoginAdmissionMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        per_address: int = LOGINS_PER_ADDRESS,
        in_all: int = LOGINS_IN_ALL,
        hold_s: float = RETRY_AFTER_S,
        held_max: int = HELD_MAX,
    ) -> None:
        self.app = app
        self.per_address, self.in_all = per_address, in_all
        self.hold_s, self.held_max = hold_s, held_max
        self._by_address: Counter[str] = Counter()
        self._total = 0  # the event loop is single-threaded: plain counters are safe
        self._held = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] != LOGIN_PATH or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        client = scope.get("client")
        address = client[0] if client else "unknown"
        if self._by_address[address] >= self.per_address or self._total >= self.in_all:
            await self._refuse(send)
            return
        self._by_address[address] += 1
        self._total += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self._total -= 1
            self._by_address[address] -= 1
            if not self._by_address[address]:
                del self._by_address[address]

    async def _refuse(self, send: Send) -> None:
        if self._held < self.held_max:
            self._held += 1
            try:
                await asyncio.sleep(self.hold_s)
            finally:
                self._held -= 1
        await _too_many(send)


async def _too_many(send: Send) -> None:
    body = json.dumps(
        {"detail": f"too many sign-ins in progress: try again in {RETRY_AFTER_S} s"}
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 429,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"retry-after", str(RETRY_AFTER_S).encode()),
                (b"connection", b"close"),  # the unread body is not waited for
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
