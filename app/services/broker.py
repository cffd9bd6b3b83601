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

A subscription to all robots' ``telemetry`` gets each robot's samples at most every
``ALL_TELEMETRY_PERIOD_S``, the latest winning (a tablet's fleet view shows a speed, not a
20 Hz trace: at 6,000 samples/s a tab parsing every one fell seconds behind and its e-stop
taps with it, `cropfollow bench ui`). ``telemetry:<robot id>`` still gets every sample.
"""

from __future__ import annotations

import asyncio
import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from pydantic import BaseModel

from app.schemas.stream import TOPIC_MESSAGES

QUEUE_DEPTH = 1000  # updates a subscriber may fall behind before it loses the oldest
ALL_TELEMETRY_PERIOD_S = 0.5  # all robots' telemetry: each robot's latest, at most 2 Hz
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
    conflate_s: float = ALL_TELEMETRY_PERIOD_S
    # Conflation of all-robots telemetry, under the broker's lock: when each robot's next
    # sample may go, and the latest one held until then (None: none held, no flush due).
    _next_s: dict[str, float] = field(default_factory=dict)
    _held: dict[str, BaseModel | Callable[[], BaseModel]] = field(default_factory=dict)

    def wants(self, topic: str) -> bool:
        return topic in self.topics or topic.partition(":")[0] in self.topics

    def conflated(self, topic: str) -> bool:
        """True for a robot's telemetry this subscription takes only as part of all robots'."""
        return topic.startswith("telemetry:") and topic not in self.topics and self.conflate_s > 0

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
        now = time.monotonic()
        lazy = not isinstance(event, BaseModel)
        with self._lock:
            targets = []
            for sub in self._subs:
                if not sub.wants(topic):
                    continue
                if sub.conflated(topic):
                    if sub._next_s.get(topic, 0.0) > now:  # too soon: hold the latest
                        if lazy:  # held: built once, now or at the flush, whoever takes it
                            event, lazy = functools.cache(event), False
                        first = topic not in sub._held
                        sub._held[topic] = event
                        if first:
                            self._flush_later(sub, topic, sub._next_s[topic] - now)
                        continue
                    sub._next_s[topic] = now + sub.conflate_s
                targets.append(sub)
        if not targets:
            return
        if not isinstance(event, BaseModel):
            event = event()
        for sub in targets:
            self._deliver(sub, topic, event)

    def _deliver(self, sub: Subscription, topic: str, event: BaseModel) -> None:
        try:
            sub.loop.call_soon_threadsafe(sub.offer, (topic, event))
        except RuntimeError:  # the subscriber's loop has closed
            self.unsubscribe(sub)

    def _flush_later(self, sub: Subscription, topic: str, delay_s: float) -> None:
        def flush() -> None:  # on the subscriber's loop
            with self._lock:
                event = sub._held.pop(topic, None)
                if event is not None:
                    sub._next_s[topic] = time.monotonic() + sub.conflate_s
            if event is not None:
                sub.offer((topic, event if isinstance(event, BaseModel) else event()))

        try:
            sub.loop.call_soon_threadsafe(sub.loop.call_later, delay_s, flush)
        except RuntimeError:
            self.unsubscribe(sub)
