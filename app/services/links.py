"""The robots connected now: a wake-up per live link, so a new command (or a camera-preview
lease: app.services.previews) goes down at once, and a way to end a link at once (a newer
link, a disabled robot, a replaced key)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from dataclasses import dataclass, field

from cropfollow.messages import Command

# WebSocket application close codes (RFC 6455 §7.4.2 leaves 4000–4999 to applications):
# 4000 + the HTTP status that says the same thing.
CLOSE_BAD_HELLO = 4400
CLOSE_UNAUTHORISED = 4401  # the key is not (or no longer) this robot's: a new key was issued
CLOSE_FORBIDDEN = 4403  # the key belongs to another robot, or the robot is disabled
CLOSE_REPLACED = 4409  # a newer link for the same robot took over
# How often a live link re-reads its robot's credentials when nothing else happens: catches
# a revocation made outside this process (the CLI on the same database). A revocation
# through the API closes the link at once.
RECHECK_S = 5.0


@dataclass(frozen=True)
class Closing:
    code: int
    reason: str  # at most 123 bytes go into a close frame (RFC 6455 §5.5: 125 less the code)


@dataclass(eq=False)
class LiveLink:
    robot_id: int
    loop: asyncio.AbstractEventLoop
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    # a tablet started or renewed watching the robot: its preview lease may be due
    previews: asyncio.Event = field(default_factory=asyncio.Event)
    closing: Closing | None = (
        None  # set once: the link ends, with this code, and sends nothing more
    )
    # commands handed over by the route that stored them (an e-stop), sent before the
    # link's next read of the database; only the link's own loop touches it
    urgent: list[Command] = field(default_factory=list)

    def take_urgent(self, cmd: Command) -> None:
        self.urgent.append(cmd)
        self.wake.set()

    @property
    def replaced(self) -> bool:
        return self.closing is not None and self.closing.code == CLOSE_REPLACED


class Links:
    def __init__(self) -> None:
        self._live: dict[int, LiveLink] = {}
        self._lock = threading.Lock()

    def attach(self, robot_id: int) -> LiveLink:
        """A new link for a robot replaces its old one (a robot that reconnected)."""
        link = LiveLink(robot_id, asyncio.get_running_loop())
        with self._lock:
            old = self._live.get(robot_id)
            self._live[robot_id] = link
        if old is not None:
            self._end(old, Closing(CLOSE_REPLACED, "a newer link for this robot replaced this one"))
        return link

    def detach(self, link: LiveLink) -> None:
        with self._lock:
            if self._live.get(link.robot_id) is link:
                del self._live[link.robot_id]

    def connected(self, robot_id: int) -> bool:
        with self._lock:
            return robot_id in self._live

    def wake(self, robot_id: int) -> None:
        self._set(robot_id, "wake")

    def push_urgent(self, robot_id: int, cmd: Command) -> None:
        """Hand a stored command to the robot's live link to send at once, without the
        link reading it back from the database (from any thread). Sent once: the link
        marks it sent, and its next read skips it."""
        with self._lock:
            link = self._live.get(robot_id)
        if link is not None:
            try:
                link.loop.call_soon_threadsafe(link.take_urgent, cmd)
            except RuntimeError:
                self.detach(link)

    def wake_previews(self, robot_id: int) -> None:
        """Tell the robot's link its watchers changed (from any thread)."""
        self._set(robot_id, "previews")

    def _set(self, robot_id: int, event: str) -> None:
        with self._lock:
            link = self._live.get(robot_id)
        if link is not None:
            try:
                link.loop.call_soon_threadsafe(getattr(link, event).set)
            except RuntimeError:
                self.detach(link)

    def revoke(self, robot_id: int, code: int, reason: str) -> bool:
        """End the robot's live link now (its credentials were withdrawn); from any thread.
        The link sends nothing more and stores nothing more. True if one was open."""
        with self._lock:
            link = self._live.pop(robot_id, None)
        if link is None:
            return False
        self._end(link, Closing(code, reason))
        return True

    def _end(self, link: LiveLink, closing: Closing) -> None:
        if link.closing is None:
            link.closing = closing  # read by the link's tasks before each send
        with contextlib.suppress(RuntimeError):  # its loop has gone: nothing left to close
            link.loop.call_soon_threadsafe(link.wake.set)
            link.loop.call_soon_threadsafe(link.previews.set)
