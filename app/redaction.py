"""Credentials out of log lines: a logging filter for uvicorn's access and error logs.

Tokens, robot keys and stream tickets may reach a URL (``?key=``, ``?ticket=``, a client
that still sends ``?access_token=``) and uvicorn logs every request line with its query. The
filter renders each record and masks query values of credential parameters, Authorization
headers, and anything shaped like one of this server's credentials (by prefix).
"""

from __future__ import annotations

import logging
import re

MASK = "***"
LOGGERS = ("uvicorn", "uvicorn.access", "uvicorn.error", "uvicorn.asgi")
_PATTERNS = (
    # a credential in a query string: ?key=… &access_token=…
    re.compile(r"(?i)([?&](?:access_token|token|key|ticket|api_key|password)=)[^&\s\"']+"),
    # an Authorization header written out
    re.compile(r"(?i)(authorization[\"']?\s*[:=]\s*[\"']?(?:bearer|basic)?\s*)[^\s\"',}]+"),
    # this server's credentials wherever they appear: tokens, robot keys, stream, camera and
    # clip frame tickets
    re.compile(r"()\bcf[clrst]_[A-Za-z0-9_%\-]+"),
)


def redact(text: str) -> str:
    for pattern in _PATTERNS:
        text = pattern.sub(lambda m: m.group(1) + MASK, text)
    return text


class RedactCredentials(logging.Filter):
    """Masks credentials in a record's rendered message (its args are folded into it)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:  # a record whose args do not fit its format: leave it to logging
            return True
        clean = redact(message)
        if clean != message:
            record.msg, record.args = clean, None
        return True


def install() -> None:
    """Put the filter on uvicorn's loggers (once): called at start-up, after uvicorn has
    configured its logging."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactCredentials) for f in logger.filters):
            logger.addFilter(RedactCredentials())
