"""Tickets an ``<img src>`` carries instead of an access token (docs/security.md): random,
kept as a keyed hash, in memory, for one scope (a robot's camera, a clip), many loads within
their lifetime and no longer than the sign-in they were asked with (the routes check that).
A restart forgets them; the tablet asks again. ``previews.FrameTickets`` and
``clip_tickets.ClipTickets`` are the two kinds."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from app.security import keyed_hash

MAX_TICKETS = 10_000  # outstanding at once, per kind: bounds the memory signed-in users can fill


class ImageTicketError(ValueError):
    """A ticket refused: unknown, expired, or for another scope; the message says which."""


@dataclass(frozen=True)
class ImageTicket:
    user_id: int
    token_hash: str  # the access token it was asked with: it ends when that ends
    scope: str  # what it opens
    expires_s: float


@dataclass
class ImageTickets:
    prefix: str
    name: str  # "frame ticket": in every refusal
    ask: str  # where a new one comes from (said when a ticket is unknown)
    expiry_hint: str  # said when one has expired
    ttl_s: float
    clock: Callable[[], float] = time.monotonic
    _held: dict[str, ImageTicket] = field(default_factory=dict)  # by keyed hash
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def issue_for(self, secret: str, user_id: int, token_hash: str, scope: str) -> str:
        ticket = self.prefix + secrets.token_urlsafe(32)
        now = self.clock()
        with self._lock:
            for k in [k for k, t in self._held.items() if t.expires_s <= now]:
                del self._held[k]
            if len(self._held) >= MAX_TICKETS:
                raise ImageTicketError(
                    f"{MAX_TICKETS} {self.name}s are outstanding; try again in {self.ttl_s:.0f} s"
                )
            self._held[keyed_hash(secret, ticket)] = ImageTicket(
                user_id, token_hash, scope, now + self.ttl_s
            )
        return ticket

    def check_for(
        self, secret: str, ticket: str, scope: str, mismatch: Callable[[str], str]
    ) -> ImageTicket:
        """The ticket's grant (it stays valid for more loads); ImageTicketError, with
        ``mismatch(held_scope)`` when it opens another scope."""
        with self._lock:
            held = self._held.get(keyed_hash(secret, ticket))
        if held is None:
            raise ImageTicketError(f"{self.name} not recognised; {self.ask}")
        if held.expires_s <= self.clock():
            raise ImageTicketError(
                f"{self.name} expired (they last {self.ttl_s:.0f} s{self.expiry_hint})"
            )
        if held.scope != scope:
            raise ImageTicketError(mismatch(held.scope))
        return held
