"""Camera previews (docs/server.md, "Camera previews"): which tablets watch which robots, the robots' latest frames, and
the frame tickets an ``<img src>`` loads them with. In memory only (``app.state.previews``):
a preview is a picture for a person, not a record, so a restart forgets them all.

- A tablet ``watch``es a robot for ``watch_s`` and renews while its screen is open. The
  robot's link (``app.routes.link``) keeps a ``LinkLease`` that turns "watched until t" into
  ``PreviewLease`` frames: one when the robot gains a watcher or a renewal moves the end,
  ``ttl_s = 0`` once the last watch has lapsed. The robot's own lease also expires by itself,
  so a link that drops stops the feed with no word from the server.
- A ``Preview`` frame from the robot is taken (``accept``) only if its base64 decodes to a JPEG
  of at most ``PREVIEW_MAX_JPEG_BYTES`` and the link holds a lease; else it is dropped and
  counted (``dropped``, by reason). The last ``kept`` frames per robot stay, each under a
  server-made number that is never reused (milliseconds since the epoch, strictly increasing),
  so ``/robots/{id}/camera/{seq}.jpg`` names one picture forever, across links and restarts.
- ``FrameTickets``: an ``<img>`` cannot send the Authorization header, and the access token
  must never be in a URL (docs/security.md). A watch answers a frame ticket (``cfc_…``):
  random, kept as a keyed hash, for that robot's frames only, many uses for ``ttl_s``, ended
  with the sign-in it came from.
"""

from __future__ import annotations

import base64
import binascii
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime

from app.schemas.camera import CameraFrame
from app.services.image_tickets import ImageTicket, ImageTicketError, ImageTickets
from app.services.links import Links
from cropfollow.messages import (
    PREVIEW_LEASE_MAX_S,
    PREVIEW_MAX_HZ,
    PREVIEW_MAX_JPEG_BYTES,
    Preview,
    PreviewLease,
)

# A tablet's watch lasts this long; it renews every RENEW_S while the robot's screen is open:
# three renewals per watch, so one lost request over farm Wi-Fi does not stop the picture.
WATCH_S = 15.0
RENEW_S = 5.0
# What a lease asks of the robot: a picture for a person, at the low end of what a lease may
# ask (cropfollow.messages.PREVIEW_MAX_HZ).
LEASE_HZ = 1.0
# Frames kept per robot: the one the stream announced may be replaced before the tablet
# loads it (a slow tablet, 2 Hz); the last few keep such a load from being a 404.
KEPT_FRAMES = 4
# A preview that arrives this soon after its lease ended is taken: it was in flight when the
# lease lapsed (a frame near PREVIEW_MAX_JPEG_BYTES over slow Wi-Fi is not sent at once).
LEASE_GRACE_S = 2.0
# A renewal goes down the link only when it moves the lease's end by at least this: tablets
# renewing at once send one lease, not one each.
RESEND_MIN_S = 1.0
# An idle link looks at its watchers this often without a wake-up (a lapse is timed exactly;
# this only bounds a missed wake-up).
IDLE_CHECK_S = 5.0
JPEG_MAGIC = b"\xff\xd8\xff"  # SOI marker + the next marker's 0xFF (JFIF/Exif): ITU T.81 B.1.1.2

TICKET_PREFIX = "cfc_"  # cf(c)amera: never taken for a token (cft_), robot key or stream ticket
# A frame ticket lasts four renewals: an <img> made with the ticket of the last renewal still
# loads, and one lost renewal does not break the picture.
TICKET_TTL_S = 4 * WATCH_S


class PreviewRefusedError(ValueError):
    """A preview dropped: ``reason`` is the counter's key, the message says what was wrong."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


TicketRefusedError = ImageTicketError  # a frame ticket refused; the message says why


@dataclass(frozen=True)
class Frame:
    robot_id: int
    seq: int  # the server's number for it (the URL's), not the robot's per-link one
    time_utc: datetime  # when the robot took it
    width: int
    height: int
    jpeg: bytes

    @property
    def url(self) -> str:
        return frame_url(self.robot_id, self.seq)

    def public(self) -> CameraFrame:
        """As the stream's ``camera`` event and the watch's ``latest`` show it."""
        return CameraFrame(
            robot_id=self.robot_id,
            seq=self.seq,
            time_utc=self.time_utc.astimezone(UTC).isoformat(),
            width=self.width,
            height=self.height,
            url=self.url,
        )


def frame_url(robot_id: int, seq: int) -> str:
    return f"/api/v1/robots/{robot_id}/camera/{seq}.jpg"


@dataclass
class LinkLease:
    """One link's lease as sent down it (a new link starts with none: a reconnected robot
    that is watched gets a lease at once)."""

    max_hz: float = LEASE_HZ
    resend_min_s: float = RESEND_MIN_S
    ends_s: float = 0.0  # on the previews' clock; 0: never leased on this link
    stopped: bool = True  # the robot was last told ttl 0 (or nothing yet)

    def due(self, watched_until_s: float, now_s: float) -> PreviewLease | None:
        """The frame to send now, if any: a lease to ``watched_until_s`` when that is later
        than the one sent (by ``resend_min_s``, or at all once the sent one has run out), ttl
        0 once the watch has lapsed."""
        if watched_until_s > now_s:
            moved_s = watched_until_s - self.ends_s
            if self.stopped or self.ends_s <= now_s or moved_s >= self.resend_min_s:
                self.ends_s, self.stopped = watched_until_s, False
                ttl_s = min(watched_until_s - now_s, PREVIEW_LEASE_MAX_S)
                return PreviewLease(ttl_s=ttl_s, max_hz=self.max_hz)
            return None
        if not self.stopped:
            self.stopped = True
            return PreviewLease(ttl_s=0.0, max_hz=self.max_hz)
        return None

    def wait_s(self, now_s: float) -> float:
        """How long the link may sleep before its lease needs another look."""
        if self.stopped:
            return IDLE_CHECK_S
        return max(0.0, min(self.ends_s - now_s, IDLE_CHECK_S))

    def holds(self, now_s: float) -> bool:
        """Whether a preview arriving now is one the server asked for."""
        return self.ends_s > 0 and now_s <= self.ends_s + LEASE_GRACE_S


class FrameTickets(ImageTickets):
    """Tickets for one robot's camera frames (``app.services.image_tickets``)."""

    def __init__(
        self, ttl_s: float = TICKET_TTL_S, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(
            TICKET_PREFIX,
            "frame ticket",
            "POST /api/v1/robots/{id}/camera/watch for one",
            "; each watch renewal answers a new one",
            ttl_s,
            clock,
        )

    def issue(self, secret: str, user_id: int, token_hash: str, robot_id: int) -> str:
        return self.issue_for(secret, user_id, token_hash, str(robot_id))

    def check(self, secret: str, ticket: str, robot_id: int) -> ImageTicket:
        """The ticket's grant (it stays valid: an <img> loads many frames with it);
        TicketRefusedError when it does not open this robot's frames."""
        return self.check_for(
            secret,
            ticket,
            str(robot_id),
            lambda held: f"this frame ticket is for robot {held}'s camera, not robot {robot_id}'s",
        )


class Previews:
    """Watchers per robot, the robots' last frames, and the frame tickets."""

    def __init__(
        self,
        links: Links,
        watch_s: float = WATCH_S,
        max_hz: float = LEASE_HZ,
        kept: int = KEPT_FRAMES,
        clock: Callable[[], float] = time.monotonic,
        wall_ms: Callable[[], int] = lambda: time.time_ns() // 1_000_000,
    ) -> None:
        if not 0 < watch_s <= PREVIEW_LEASE_MAX_S:
            raise ValueError(f"watch_s must lie in (0, {PREVIEW_LEASE_MAX_S}] s, got {watch_s}")
        if not 0 < max_hz <= PREVIEW_MAX_HZ:
            raise ValueError(f"max_hz must lie in (0, {PREVIEW_MAX_HZ}] Hz, got {max_hz}")
        if kept < 1:
            raise ValueError(f"kept must be at least 1 frame, got {kept}")
        self.links, self.watch_s, self.max_hz, self.kept = links, watch_s, max_hz, kept
        self.resend_min_s = min(RESEND_MIN_S, watch_s / 4)  # a short watch (tests) renews too
        self.clock, self._wall_ms = clock, wall_ms
        self.tickets = FrameTickets(clock=clock)
        self.dropped: Counter[str] = Counter()  # previews refused, by reason
        self.accepted = 0
        self._watchers: dict[int, dict[str, float]] = {}  # robot → watcher → until (clock)
        self._frames: dict[int, deque[Frame]] = {}
        self._last_seq: dict[int, int] = {}
        self._lock = threading.Lock()

    def link_lease(self) -> LinkLease:
        return LinkLease(max_hz=self.max_hz, resend_min_s=self.resend_min_s)

    def watch(self, robot_id: int, watcher: str) -> float:
        """``watcher`` (a tablet's sign-in) watches the robot for ``watch_s`` from now; the
        robot's link is woken to send the lease. Returns when the watch ends (clock)."""
        until_s = self.clock() + self.watch_s
        with self._lock:
            self._watchers.setdefault(robot_id, {})[watcher] = until_s
        self.links.wake_previews(robot_id)
        return until_s

    def watched_until(self, robot_id: int) -> float:
        """When the robot's last watch ends (clock); 0.0 when nobody watches it."""
        now = self.clock()
        with self._lock:
            watchers = self._watchers.get(robot_id)
            if not watchers:
                return 0.0
            for w in [w for w, until_s in watchers.items() if until_s <= now]:
                del watchers[w]
            if not watchers:
                del self._watchers[robot_id]
                return 0.0
            return max(watchers.values())

    def accept(self, robot_id: int, preview: Preview, leased: bool) -> Frame:
        """Keep a robot's preview as its latest frame; PreviewRefusedError (counted) if it is not
        a JPEG within the limit or the link holds no lease (``leased``)."""
        try:
            if not leased:
                raise PreviewRefusedError(
                    "no_lease",
                    "preview dropped: this link holds no preview lease (send previews only "
                    "while a PreviewLease with ttl_s > 0 is in force)",
                )
            try:
                jpeg = base64.b64decode(preview.jpeg_b64, validate=True)
            except (binascii.Error, ValueError):
                raise PreviewRefusedError(
                    "bad_base64", "preview dropped: jpeg_b64 is not valid base64"
                ) from None
            if len(jpeg) > PREVIEW_MAX_JPEG_BYTES:
                raise PreviewRefusedError(
                    "too_big",
                    f"preview dropped: the JPEG is {len(jpeg)} bytes; at most "
                    f"{PREVIEW_MAX_JPEG_BYTES} (send ~320x240 at quality ~60)",
                )
            if not jpeg.startswith(JPEG_MAGIC):
                raise PreviewRefusedError(
                    "not_jpeg", "preview dropped: jpeg_b64 does not hold a JPEG (no FF D8 FF)"
                )
        except PreviewRefusedError as exc:
            with self._lock:
                self.dropped[exc.reason] += 1
            raise
        with self._lock:
            seq = max(self._last_seq.get(robot_id, 0) + 1, self._wall_ms())
            self._last_seq[robot_id] = seq
            frame = Frame(robot_id, seq, preview.time_utc, preview.width, preview.height, jpeg)
            self._frames.setdefault(robot_id, deque(maxlen=self.kept)).append(frame)
            self.accepted += 1
        return frame

    def latest(self, robot_id: int) -> Frame | None:
        with self._lock:
            frames = self._frames.get(robot_id)
            return frames[-1] if frames else None

    def frame(self, robot_id: int, seq: int) -> Frame | None:
        """One of the robot's last ``kept`` frames; None once it has gone."""
        with self._lock:
            return next((f for f in self._frames.get(robot_id, ()) if f.seq == seq), None)
