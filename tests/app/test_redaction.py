"""Credentials never reach a log line: uvicorn's access and error records pass a filter that
masks tokens, robot keys and stream tickets, in query strings, headers and anywhere else."""

from __future__ import annotations

import logging

from app.redaction import MASK, RedactCredentials
from tests.fleet import Fleet

TOKEN = "cft_Zm9vYmFyYmF6cXV4-_0123456789abcdefghijklmno"
KEY = "cfr_12_c2VjcmV0LXNlY3JldC1zZWNyZXQtc2VjcmV0"


def _through_filter(name: str, msg: str, *args: object) -> str:
    record = logging.LogRecord(name, logging.INFO, __file__, 1, msg, args, None)
    assert RedactCredentials().filter(record)
    return record.getMessage()


def test_access_log_lines_are_masked() -> None:
    # uvicorn.access's own format and arguments (uvicorn/protocols/http/h11_impl.py)
    line = _through_filter(
        "uvicorn.access",
        '%s - "%s %s HTTP/%s" %d',
        "127.0.0.1:5000",
        "GET",
        f"/api/v1/stream?topics=fleet&access_token={TOKEN}",
        "1.1",
        200,
    )
    assert TOKEN not in line and f"access_token={MASK}" in line and "topics=fleet" in line


def test_websocket_and_error_log_lines_are_masked() -> None:
    line = _through_filter(
        "uvicorn.error",
        '%s - "WebSocket %s" [accepted]',
        "127.0.0.1:5000",
        f"/api/v1/robots/12/link?key={KEY}",
    )
    assert KEY not in line and f"key={MASK}" in line
    line = _through_filter("uvicorn.error", "headers %r", {"authorization": f"Bearer {TOKEN}"})
    assert TOKEN not in line
    line = _through_filter("uvicorn.error", "ticket cfs_abcdefgh_ij used twice")
    assert "cfs_abcdefgh" not in line
    line = _through_filter("uvicorn.error", "frame ticket cfc_abcdefgh_ij expired")
    assert "cfc_abcdefgh" not in line  # a camera frame ticket


def test_the_server_installs_the_filter(fleet: Fleet) -> None:
    """The fleet fixture's app has run its start-up: uvicorn's loggers carry the filter."""
    for name in ("uvicorn.access", "uvicorn.error"):
        filters = logging.getLogger(name).filters
        assert any(isinstance(f, RedactCredentials) for f in filters), name
