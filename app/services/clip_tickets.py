"""Clip frame tickets: what an ``<img src>`` of a clip's frame carries instead of a token.

An ``<img>`` cannot send the Authorization header and an access token must never be in a
URL (docs/security.md). ``POST /clips/{sha256}/frame-ticket`` answers a ticket (``cfl_…``,
random, kept as a keyed hash, in memory) that opens that clip's frames only, many times,
for ``TICKET_TTL_S``, and no longer than the sign-in it was asked with (the route checks
that). A restart forgets them; the tablet asks again.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from app.security import keyed_hash

TICKET_PREFIX = "cfl_"  # cf c(l)ip: never taken for a token (cft_), key, stream or camera ticket
# A person labels a clip for minutes: a ticket lasts ten, and the tablet asks for a new one
# when an image is refused (401).
TICKET_TTL_S = 600.0
MAX_TICKETS = 10_000  # outstanding at once: bounds the memory signed-in users can fill


class ClipTicketError(ValueError):
    """A ticket refused: unknown, expired, or for another clip; the message says which."""


@dataclass(frozen=True)
class ClipTicket:
    user_id: int
    token_hash: str  # the access token it was asked with: it ends when that ends
    sha256: str
    expires_s: float


class ClipTickets:
    def __init__(
        self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s, self.clock = ttl_s, clock
        self._held: dict[str, ClipTicket] = {}  # by keyed hash
        self._lock = threading.Lock()

    def issue(self, secret: str, user_id: int, token_hash: str, sha256: str) -> str:
        ticket = TICKET_PREFIX + secrets.token_urlsafe(32)
        now = self.clock()
        with self._lock:
            for k in [k for k, t in self._held.items() if t.expires_s <= now]:
                del self._held[k]
            if len(self._held) >= MAX_TICKETS:
                raise ClipTicketError(
                    f"{MAX_TICKETS} clip frame tickets are outstanding; try again in "
                    f"{self.ttl_s:.0f} s"
                )
            self._held[keyed_hash(secret, ticket)] = ClipTicket(
                user_id, token_hash, sha256, now + self.ttl_s
            )
        return ticket

    def check(self, secret: str, ticket: str, sha256: str) -> ClipTicket:
        """The ticket's grant (it stays valid for more frames); ClipTicketError when it does
        not open this clip's frames."""
        with self._lock:
            held = self._held.get(keyed_hash(secret, ticket))
        if held is None:
            raise ClipTicketError(
                "clip frame ticket not recognised; POST /api/v1/clips/{sha256}/frame-ticket for one"
            )
        if held.expires_s <= self.clock():
            raise ClipTicketError(
                f"clip frame ticket expired (they last {self.ttl_s:.0f} s); ask for a new one"
            )
        if held.sha256 != sha256:
            raise ClipTicketError(
                f"this ticket opens the frames of clip {held.sha256[:12]}…, not {sha256[:12]}…"
            )
        return held
