"""Camera previews for a person watching the robot on a tablet (docs/robot.md, "Camera previews").

The server grants a lease (``PreviewLease``: seconds from now, at most ``max_hz``) while a
tablet watches; ``PreviewFeed`` keeps it and, when a frame is due, turns the camera frame into
a small JPEG (``PREVIEW_WIDTH`` x ``PREVIEW_HEIGHT``, quality ``JPEG_QUALITY``) and hands it to
the link client, which sends it only when nothing else is waiting (``robot_agent.link``).
The lease expires by itself: a link that drops stops the previews without a word from the
server. Nothing here touches the outbox: a preview that cannot go now is dropped.

Who offers frames: the simulator's closed loop (rendered frames) and ``drive_realtime`` (the
frames the agent's perception reads), both through ``FleetReporter.preview_wanted`` /
``offer_frame``, which ask this feed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from cropfollow.messages import PREVIEW_MAX_HZ, PREVIEW_MAX_JPEG_BYTES

# The simulator's frame size (DESIGN.md's renderer target is at 320x240); quality 60 keeps the
# rows and stalks readable to a person at a fraction of the bytes of a lossless frame.
PREVIEW_WIDTH, PREVIEW_HEIGHT = 320, 240
JPEG_QUALITY = 60
# A frame too busy for the limit at JPEG_QUALITY (sensor noise) is tried once at this.
JPEG_QUALITY_FALLBACK = 30


@dataclass(frozen=True)
class PreviewJpeg:
    """An encoded preview, ready for the link client to number and send."""

    jpeg: bytes
    width: int
    height: int
    time_utc: datetime  # when the frame was offered (the camera's clock is not UTC)


# Hands a preview to the link: True if it will go now (nothing else waiting), else dropped.
Submit = Callable[[PreviewJpeg], bool]


def encode_preview(
    frame_bgr: np.ndarray,
    width: int = PREVIEW_WIDTH,
    height: int = PREVIEW_HEIGHT,
    quality: int = JPEG_QUALITY,
) -> bytes | None:
    """The frame resized to ``width`` x ``height`` as a JPEG within the wire's limit (at
    ``quality``, else once at ``JPEG_QUALITY_FALLBACK``); None if even that is too big."""
    import cv2

    if frame_bgr.ndim not in (2, 3) or frame_bgr.size == 0:
        raise ValueError(
            f"a preview needs an (H, W, 3) BGR or (H, W) grey image, got shape {frame_bgr.shape}"
        )
    image = np.ascontiguousarray(frame_bgr)
    if image.dtype != np.uint8:
        raise ValueError(f"a preview needs a uint8 image, got {image.dtype}")
    # INTER_AREA: the usual choice for shrinking (no moiré from the crop rows' fine pattern)
    small = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    for q in (quality, min(quality, JPEG_QUALITY_FALLBACK)):
        ok, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok and len(buf) <= PREVIEW_MAX_JPEG_BYTES:
            return bytes(buf)
    return None


class PreviewFeed:
    """The robot's preview lease and its rate. Thread-safe: the link client (its event loop's
    thread) sets the lease and the submit function; the agent or simulator thread calls
    ``wanted`` and ``offer``.

    The lease and the rate are kept on ``clock`` (wall time, monotonic): the lease is the
    server's seconds, and a simulator may run faster than real time. ``now_s`` in ``wanted`` and
    ``offer`` is the caller's time of the frame, kept as ``last_offer_s`` (its run log's
    clock), not used to time the feed."""

    def __init__(
        self,
        clock: Callable[[], float] = time.monotonic,
        width: int = PREVIEW_WIDTH,
        height: int = PREVIEW_HEIGHT,
        quality: int = JPEG_QUALITY,
    ) -> None:
        if not (16 <= width <= 4096 and 16 <= height <= 4096):
            raise ValueError(f"preview size must lie in 16..4096 px a side, got {width}x{height}")
        if not 1 <= quality <= 100:
            raise ValueError(f"JPEG quality must lie in 1..100, got {quality}")
        self.clock, self.width, self.height, self.quality = clock, width, height, quality
        self._lock = threading.Lock()
        self._lease_until_s = 0.0
        self._period_s = 1.0
        self._next_due_s = float("-inf")
        self._submit: Submit | None = None
        self._busy: Callable[[], bool] = lambda: False
        self.last_offer_s: float | None = None
        self.handed = 0  # previews the link took
        self.refused = 0  # offered while wanted, but the link could not send it now
        self.too_big = 0  # frames that did not fit the limit even at the fallback quality

    def attach(self, submit: Submit, busy: Callable[[], bool]) -> None:
        """The link client: ``submit`` takes a preview to send, ``busy`` says whether one
        is waiting or unacknowledged."""
        with self._lock:
            self._submit, self._busy = submit, busy

    def lease(self, ttl_s: float, max_hz: float) -> None:
        """A ``PreviewLease`` arrived: previews for ``ttl_s`` from now (0: stop now), at most
        ``max_hz`` (capped at the wire's ``PREVIEW_MAX_HZ``)."""
        if ttl_s < 0 or max_hz <= 0:
            raise ValueError(f"a lease needs ttl_s >= 0 and max_hz > 0, got {ttl_s}, {max_hz}")
        with self._lock:
            self._lease_until_s = self.clock() + ttl_s if ttl_s > 0 else 0.0
            self._period_s = 1.0 / min(max_hz, PREVIEW_MAX_HZ)

    def end_lease(self) -> None:
        """The link dropped: its lease ends with it (a new link's server sends its own)."""
        with self._lock:
            self._lease_until_s = 0.0

    def leased(self) -> bool:
        with self._lock:
            return self.clock() < self._lease_until_s

    def wanted(self, now_s: float) -> bool:
        """Whether to offer a frame now: a lease is in force, the next frame is due (at most
        ``max_hz``), and no preview is waiting or unacknowledged on the link."""
        with self._lock:
            t = self.clock()
            return (
                self._submit is not None
                and t < self._lease_until_s
                and t >= self._next_due_s
                and not self._busy()
            )

    def offer(self, frame_bgr: np.ndarray, now_s: float) -> bool:
        """Encode the frame and hand it to the link if it is wanted now; True if the link
        took it. A frame not wanted (or that the link cannot send now) is dropped."""
        if not self.wanted(now_s):
            return False
        jpeg = encode_preview(frame_bgr, self.width, self.height, self.quality)
        with self._lock:
            self.last_offer_s = now_s
            if jpeg is None:
                self.too_big += 1
                return False
            submit, t = self._submit, self.clock()
            # due again one period after this one (not after now + encode time: keeps max_hz)
            self._next_due_s = t + self._period_s
        assert submit is not None  # wanted() checked it; attach() never clears it
        took = submit(PreviewJpeg(jpeg, self.width, self.height, datetime.now(UTC)))
        with self._lock:
            if took:
                self.handed += 1
            else:
                self.refused += 1
        return took
