"""The writer lock's fast lane: an urgent writer goes before ordinary ones already waiting."""

from __future__ import annotations

import threading
import time

from app.db import WriterLock


def _waiter(lock: WriterLock, name: str, urgent: bool, order: list[str]) -> threading.Thread:
    def run() -> None:
        with lock.hold(urgent):
            order.append(name)

    t = threading.Thread(target=run)
    t.start()
    return t


def _queued(lock: WriterLock, n: int) -> None:
    deadline = time.monotonic() + 5
    while len(lock._urgent) + len(lock._ordinary) < n:
        assert time.monotonic() < deadline, "the waiters never queued"
        time.sleep(0.001)


def test_an_urgent_writer_goes_first_and_ordinary_ones_keep_their_order() -> None:
    lock, order = WriterLock(), []
    lock.acquire()
    threads = []
    for i, (name, urgent) in enumerate(
        [("batch-1", False), ("batch-2", False), ("estop", True), ("batch-3", False)]
    ):
        threads.append(_waiter(lock, name, urgent, order))
        _queued(lock, i + 1)  # each waits before the next arrives
    lock.release()
    for t in threads:
        t.join(5)
    assert order == ["estop", "batch-1", "batch-2", "batch-3"]


def test_the_lock_is_free_again_after_the_last_waiter_and_excludes_while_held() -> None:
    lock, inside, peak = WriterLock(), [0], [0]

    def work() -> None:
        for _ in range(200):
            with lock.hold():
                inside[0] += 1
                peak[0] = max(peak[0], inside[0])
                inside[0] -= 1

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert peak[0] == 1
    assert not lock._held  # the last release handed it to no one
    with lock.hold(urgent=True):
        assert lock._held
