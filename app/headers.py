"""Security headers on every HTTP answer, and validation errors that never echo secrets.

A pure ASGI middleware (no ``BaseHTTPMiddleware``: it would buffer the event stream). It
adds a header only where the route has not set its own, so ``/docs`` can widen the CSP
for its inline script by hash.
"""

from __future__ import annotations

import base64
import hashlib
import re
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

# The app serves its own scripts and styles only (no inline script); no frames, no plugins,
# no <base> tricks. Images also as blob: and data: (camera frames, generated icons).
APP_CSP = (
    "default-src 'self'; img-src 'self' blob: data:; base-uri 'none'; object-src 'none'; "
    "frame-ancestors 'none'; form-action 'self'"
)
HEADERS = {
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "x-frame-options": "DENY",
    "content-security-policy": APP_CSP,
}
# Answers of the API carry tokens, robot keys and live state: never kept by a cache.
NO_STORE_PREFIX = "/api/"
SECRET_FIELD = re.compile(r"password|secret|key|token|credential", re.IGNORECASE)
INLINE_SCRIPT = re.compile(r"<script>(.*?)</script>", re.DOTALL)


def docs_csp(html: str) -> str:
    """The CSP for a Swagger UI page: its own inline scripts by hash, nothing else inline
    but styles (Swagger UI sets style attributes as it renders), images also as data: URIs
    (its icons)."""
    hashes = " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(s.encode()).digest()).decode() + "'"
        for s in INLINE_SCRIPT.findall(html)
    )
    return (
        f"default-src 'self'; script-src 'self' {hashes}; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data:; base-uri 'none'; object-src 'none'; frame-ancestors 'none'; "
        "form-action 'self'"
    )


class SecurityHeadersMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = dict(HEADERS)
        if scope["path"].startswith(NO_STORE_PREFIX):
            extra["cache-control"] = "no-store"

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.decode().lower() for name, _ in headers}
                headers += [(k.encode(), v.encode()) for k, v in extra.items() if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def without_secret_inputs(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Validation errors as FastAPI gives them, less any ``input`` that may hold a secret: one
    whose location names a password, secret, key or token, and any object or list (a whole
    body, which may hold one)."""
    out = []
    for error in errors:
        error = dict(error)
        secret = any(SECRET_FIELD.search(str(part)) for part in error.get("loc", ()))
        if secret or isinstance(error.get("input"), dict | list):
            error.pop("input", None)
        out.append(error)
    return out
