"""Waiting for something another thread or process does: the one polling helper the tests use,
so no test synchronises with a bare ``time.sleep``."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

POLL_S = 0.1  # polling over HTTP at 50 Hz starved the robot threads in the same process (a run never saw its pause); 10 Hz does not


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
