"""Live updates for tablets: an in-process publish/subscribe that server-sent events read.

Publishers are request threads and the ingest path; subscribers are asyncio tasks, so an
update is handed to each subscriber's loop with ``call_soon_threadsafe``. A subscriber that
falls more than ``QUEUE_DEPTH`` updates behind loses the oldest ones and is told so (a
``lagged`` event with the count) rather than slowing ingest down.

Topics: ``fleet`` (robot status), ``telemetry:<robot id>``, ``interventions``, ``commands``,
``rollouts``, ``runs``. A subscription to ``telemetry`` takes every robot's telemetry. Each
topic's payload is a pydantic model, the one ``app.schemas.stream`` names for it; one that is
costly to build at ingest rates (telemetry) may be given as a function, called only when a
subscriber wants the topic.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from pydantic import BaseModel

from app.schemas.stream import TOPIC_MESSAGES

QUEUE_DEPTH = 1000  # updates a subscriber may fall behind before it loses the oldest
TOPICS = tuple(TOPIC_MESSAGES)


def topic_valid(topic: str) -> bool:
    base, _, robot = topic.partition(":")
    return base in TOPICS and (not robot or (base == "telemetry" and robot.isdigit()))


@dataclass(eq=False)
class Subscription:
    topics: frozenset[str]
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue[tuple[str, BaseModel]] = field(
        default_factory=lambda: asyncio.Queue(QUEUE_DEPTH)
    )
    lagged: int = 0

    def wants(self, topic: str) -> bool:
        return topic in self.topics or topic.partition(":")[0] in self.topics

    def offer(self, item: tuple[str, BaseModel]) -> None:
        if self.queue.full():
            self.queue.get_nowait()
            self.lagged += 1
        self.queue.put_nowait(item)


class Broker:
    def __init__(self) -> None:
        self._subs: list[Subscription] = []
        self._lock = threading.Lock()

    def subscribe(self, topics: set[str]) -> Subscription:
        sub = Subscription(frozenset(topics), asyncio.get_running_loop())
        with self._lock:
            self._subs.append(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def publish(self, topic: str, event: BaseModel | Callable[[], BaseModel]) -> None:
        with self._lock:
            targets = [s for s in self._subs if s.wants(topic)]
        if not targets:
            return
        if not isinstance(event, BaseModel):
            event = event()
        for sub in targets:
            try:
                sub.loop.call_soon_threadsafe(sub.offer, (topic, event))
            except RuntimeError:  # the subscriber's loop has closed
                self.unsubscribe(sub)
