"""The robots connected now: a wake-up per live link, so a new command goes down at once."""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field


@dataclass(eq=False)
class LiveLink:
    robot_id: int
    loop: asyncio.AbstractEventLoop
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    replaced: bool = False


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
            old.replaced = True
            old.loop.call_soon_threadsafe(old.wake.set)
        return link

    def detach(self, link: LiveLink) -> None:
        with self._lock:
            if self._live.get(link.robot_id) is link:
                del self._live[link.robot_id]

    def connected(self, robot_id: int) -> bool:
        with self._lock:
            return robot_id in self._live

    def wake(self, robot_id: int) -> None:
        with self._lock:
            link = self._live.get(robot_id)
        if link is not None:
            try:
                link.loop.call_soon_threadsafe(link.wake.set)
            except RuntimeError:
                self.detach(link)
