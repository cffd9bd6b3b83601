"""The tablet app (``frontend/``) served at ``/``: static ES modules, no build step.

Cache rules: ``vendor/`` files have versioned names and are kept a year (immutable); the
app's own modules and pages are ``no-cache`` with an ETag, so a new release is picked up on
the next load at the cost of a 304 per file. A path with no file extension that matches no
file is a client-side route and gets ``index.html``; a missing asset is a 404, never the app
(a page that imports a missing module must fail loudly, not parse HTML as JavaScript).
"""

from __future__ import annotations

import hashlib
import mimetypes
from pathlib import Path

from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.responses import FileResponse
from starlette.convertors import Convertor, register_url_convertor

FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"
INDEX = "index.html"
# Vendored libraries carry their version in the file name (frontend/vendor/refresh.sh)
VENDOR_CACHE = "public, max-age=31536000, immutable"
APP_CACHE = "no-cache"  # revalidate every time: the ETag makes that a 304 when unchanged
# Paths the server owns: an unknown one there is the API's own 404 (any method), never the
# app's page, so the app's route does not match them at all
SERVER_PREFIXES = ("api/", "docs", "static/", "openapi.json")
# .js must be served as JavaScript for <script type=module> and import() to run it
MEDIA_TYPES = {".js": "text/javascript", ".mjs": "text/javascript", ".css": "text/css"}


class AppPath(Convertor[str]):
    """Any path not under ``SERVER_PREFIXES`` (a negative lookahead in the route's regex)."""

    regex = "(?!" + "|".join(p.replace(".", r"\.") for p in SERVER_PREFIXES) + ").*"

    def convert(self, value: str) -> str:
        return value

    def to_string(self, value: str) -> str:
        return value


register_url_convertor("app_path", AppPath())


def _etag(path: Path) -> str:
    stat = path.stat()
    return (
        '"' + hashlib.sha256(f"{stat.st_mtime_ns}-{stat.st_size}".encode()).hexdigest()[:32] + '"'
    )


def _resolve(root: Path, url_path: str) -> Path | None:
    """The file under ``root`` that ``url_path`` names, or None (also for ``..`` escapes)."""
    if not url_path or "\x00" in url_path:
        return None
    candidate = (root / url_path).resolve()
    if not candidate.is_relative_to(root) or not candidate.is_file():
        return None
    return candidate


def _file(request: Request, path: Path, cache: str) -> Response:
    etag = _etag(path)
    headers = {"cache-control": cache, "etag": etag}
    if etag in {t.strip() for t in request.headers.get("if-none-match", "").split(",")}:
        return Response(status_code=304, headers=headers)
    media = MEDIA_TYPES.get(path.suffix) or mimetypes.guess_type(path.name)[0]
    return FileResponse(path, media_type=media, headers=headers)


def mount_frontend(app: FastAPI, root: Path = FRONTEND_DIR) -> None:
    """Serve the app from ``root``; call after every API router (this route catches all)."""
    root = root.resolve()
    if not (root / INDEX).is_file():
        raise RuntimeError(f"the tablet app is missing: no {root / INDEX} (a broken checkout?)")

    @app.api_route("/{url_path:app_path}", methods=["GET", "HEAD"], include_in_schema=False)
    async def frontend(url_path: str, request: Request) -> Response:
        found = _resolve(root, url_path)
        if found is not None:
            cache = VENDOR_CACHE if url_path.startswith("vendor/") else APP_CACHE
            return _file(request, found, cache)
        if "." in url_path.rsplit("/", 1)[-1]:  # names a file: an asset that is not there
            raise HTTPException(404, f"no file /{url_path} in the app")
        return _file(request, root / INDEX, APP_CACHE)  # a client-side route: the app
