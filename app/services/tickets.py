"""Stream tickets: short-lived, single-use credentials for ``/stream?ticket=…``.

A browser's EventSource cannot set an Authorization header, and a bearer token in a URL is
written to access logs, proxies' logs and browser history. A ticket is what goes into the
URL instead: made for a signed-in user (``POST /api/v1/stream/ticket``), for the topics
named then, valid ``TICKET_TTL_S`` and once. Kept in memory (the server is one process): a
restart voids the tickets in flight, which a tablet asks again for.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from app.security import keyed_hash

TICKET_PREFIX = "cfs_"  # cf(s)tream: never taken for an access token (cft_) or robot key (cfr_)
TICKET_TTL_S = 30.0  # time to open the EventSource after asking, with room for a slow tablet
MAX_OUTSTANDING = 10_000  # tickets held at once: bounds the memory signed-in users can fill


class TicketError(ValueError):
    """A ticket refused: unknown, used, expired, or for other topics; the message says which."""


@dataclass(frozen=True)
class Ticket:
    user_id: int
    token_hash: str  # the access token it was made with: the stream ends when that ends
    topics: frozenset[str]
    expires_s: float  # on the tickets' clock


class StreamTickets:
    def __init__(
        self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.ttl_s, self._clock = ttl_s, clock
        self._tickets: dict[str, Ticket] = {}  # by keyed hash, as tokens are stored
        self._lock = threading.Lock()

    def issue(self, secret: str, user_id: int, token_hash: str, topics: set[str]) -> str:
        ticket = TICKET_PREFIX + secrets.token_urlsafe(32)
        now = self._clock()
        with self._lock:
            for k in [k for k, t in self._tickets.items() if t.expires_s <= now]:
                del self._tickets[k]
            if len(self._tickets) >= MAX_OUTSTANDING:
                raise TicketError(
                    f"{MAX_OUTSTANDING} stream tickets are outstanding; try again in "
                    f"{self.ttl_s:.0f} s"
                )
            self._tickets[keyed_hash(secret, ticket)] = Ticket(
                user_id, token_hash, frozenset(topics), now + self.ttl_s
            )
        return ticket

    def redeem(self, secret: str, ticket: str, topics: set[str]) -> Ticket:
        """The ticket's grant, used up; TicketError when it cannot open this stream."""
        with self._lock:
            held = self._tickets.pop(keyed_hash(secret, ticket), None)
        if held is None:
            raise TicketError(
                "stream ticket not recognised or already used; ask for a new one at "
                "POST /api/v1/stream/ticket"
            )
        if held.expires_s <= self._clock():
            raise TicketError(
                f"stream ticket expired (tickets last {self.ttl_s:.0f} s); ask for a new one"
            )
        if not topics <= held.topics:
            raise TicketError(
                f"this stream ticket is for topics {','.join(sorted(held.topics))}, not "
                f"{','.join(sorted(topics - held.topics))}; ask for one naming them"
            )
        return held
