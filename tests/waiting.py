"""Waiting for something another thread or process does: the one polling helper the tests use,
so no test synchronises with a bare ``time.sleep``."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

# 10 Hz: at 50 Hz a test's HTTP polling starved the robot threads sharing its interpreter
# (the real-robot fleet test's run never saw its pause, 3 runs in 4 under load)
POLL_S = 0.1


def until(check: Callable[[], T], timeout_s: float = 15.0, what: str = "the condition") -> T:
    """Poll ``check`` until it returns something truthy and return that; fail after
    ``timeout_s`` saying what was awaited."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(POLL_S)
