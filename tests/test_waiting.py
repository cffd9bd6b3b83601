"""The polling helper returns what it waited for and fails saying what it awaited."""

from __future__ import annotations

import threading

import pytest

from tests.waiting import until


def test_until_returns_the_value_set_by_another_thread() -> None:
    box: list[int] = []
    threading.Timer(0.05, lambda: box.append(7)).start()
    assert until(lambda: box, timeout_s=5.0) == [7]


def test_until_fails_naming_what_it_waited_for() -> None:
    with pytest.raises(AssertionError, match="the outbox to drain"):
        until(lambda: False, timeout_s=0.05, what="the outbox to drain")
