"""Fixtures every test package may use, registered once as a plugin (not re-exported)."""

from __future__ import annotations

import pytest

pytest_plugins = ("tests.fleet",)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The browser tests last: Playwright's sync API runs an event loop in the main thread
    for as long as the session's browser is open, and a later test's ``asyncio.run`` would
    find it running ("cannot be called from a running event loop")."""
    items.sort(key=lambda item: "tests/frontend/" in item.nodeid.replace("\\", "/"))
