"""Clip frame tickets: what an ``<img src>`` of a clip's frame carries instead of a token.

An ``<img>`` cannot send the Authorization header and an access token must never be in a
URL (docs/security.md). ``POST /clips/{sha256}/frame-ticket`` answers a ticket (``cfl_…``;
``app.services.image_tickets``) that opens that clip's frames only, many times, for
``TICKET_TTL_S``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from app.services.image_tickets import ImageTicket, ImageTicketError, ImageTickets

TICKET_PREFIX = "cfl_"  # cf c(l)ip: never taken for a token (cft_), key, stream or camera ticket
# A person labels a clip for minutes: a ticket lasts ten, and the tablet asks for a new one
# when an image is refused (401).
TICKET_TTL_S = 600.0
ClipTicketError = ImageTicketError


class ClipTickets(ImageTickets):
    def __init__(
        self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(
            TICKET_PREFIX,
            "clip frame ticket",
            "POST /api/v1/clips/{sha256}/frame-ticket for one",
            "; ask for a new one",
            ttl_s,
            clock,
        )

    def issue(self, secret: str, user_id: int, token_hash: str, sha256: str) -> str:
        return self.issue_for(secret, user_id, token_hash, sha256)

    def check(self, secret: str, ticket: str, sha256: str) -> ImageTicket:
        """The ticket's grant; ClipTicketError when it does not open this clip's frames."""
        return self.check_for(
            secret,
            ticket,
            sha256,
            lambda held: f"this ticket opens the frames of clip {held[:12]}…, not {sha256[:12]}…",
        )
