"""docs/flywheel.md's upload protocol as an httpx.MockTransport handler, with the faults the
uploader must survive (a dropped link mid-chunk, a 409 with another offset, a 422)."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import httpx

ROBOT_ID = 7
ROBOT_KEY = "cfr_7_secret"
MAX_CHUNK = 1 << 20


@dataclass
class ContractServer:
    partial: dict[str, bytearray] = field(default_factory=dict)
    sizes: dict[str, int] = field(default_factory=dict)
    stored: dict[str, bytes] = field(default_factory=dict)
    meta: dict[str, dict[str, Any]] = field(default_factory=dict)
    requested: set[str] = field(default_factory=set)
    calls: list[tuple[str, str, int | None, int]] = field(default_factory=list)
    # faults
    drop_mid_chunk: bool = False  # keep half the next PATCH's bytes, then drop the link
    conflict_to: int | None = None  # on the next PATCH, the server holds this many bytes: 409
    refuse_whole: int = 0  # the next this many completed clips fail the check: 422
    refusals: int = 0

    def transport(self) -> httpx.MockTransport:
        return httpx.MockTransport(self.handle)

    def patches(self) -> list[tuple[int | None, int]]:
        return [(off, n) for m, _, off, n in self.calls if m == "PATCH"]

    def handle(self, request: httpx.Request) -> httpx.Response:
        if request.headers.get("authorization") != f"Bearer {ROBOT_KEY}":
            return httpx.Response(401, json={"detail": "robot key missing or wrong"})
        path, method = request.url.path, request.method
        offset_header = request.headers.get("upload-offset")
        body = request.read()
        self.calls.append(
            (method, path, None if offset_header is None else int(offset_header), len(body))
        )
        if method == "POST" and path == f"/api/v1/robots/{ROBOT_ID}/clips":
            return self._post(json.loads(body))
        if path.startswith("/api/v1/clips/"):
            sha = path.rsplit("/", 1)[1]
            if method == "HEAD":
                return self._head(sha)
            if method == "PATCH":
                return self._patch(sha, offset_header, body, request)
        return httpx.Response(404, json={"detail": f"no route {method} {path}"})

    def _answer(self, sha: str, code: int) -> httpx.Response:
        complete = sha in self.stored
        offset = self.sizes[sha] if complete else len(self.partial[sha])
        return httpx.Response(
            code,
            json={
                "sha256": sha,
                "offset": offset,
                "complete": complete,
                "requested": sha in self.requested,
            },
        )

    def _post(self, body: dict[str, Any]) -> httpx.Response:
        sha, size, meta = body["sha256"], body["bytes"], body["meta"]
        if "frames" in meta or not isinstance(size, int):
            return httpx.Response(422, json={"detail": "meta is clip.json without frames"})
        if sha in self.stored or sha in self.partial:
            return self._answer(sha, 200)
        self.partial[sha], self.sizes[sha], self.meta[sha] = bytearray(), size, meta
        return self._answer(sha, 201)

    def _head(self, sha: str) -> httpx.Response:
        if sha in self.stored:
            return httpx.Response(200, headers={"Upload-Offset": str(self.sizes[sha])})
        if sha in self.partial:
            return httpx.Response(200, headers={"Upload-Offset": str(len(self.partial[sha]))})
        return httpx.Response(404)

    def _patch(
        self, sha: str, offset_header: str | None, body: bytes, request: httpx.Request
    ) -> httpx.Response:
        if sha not in self.partial:
            return httpx.Response(404, json={"detail": "no upload begun for this clip"})
        if request.headers.get("content-type") != "application/octet-stream":
            return httpx.Response(415)
        if len(body) > MAX_CHUNK:
            return httpx.Response(413, json={"detail": "a chunk is at most 1 MiB"})
        have = self.partial[sha]
        if self.conflict_to is not None:
            del have[self.conflict_to :]
            self.conflict_to = None
        if offset_header is None or int(offset_header) != len(have):
            return httpx.Response(409, headers={"Upload-Offset": str(len(have))})
        if self.drop_mid_chunk:
            self.drop_mid_chunk = False
            have += body[: len(body) // 2]
            raise httpx.ReadError("connection reset by peer", request=request)
        have += body
        if len(have) > self.sizes[sha]:
            del self.partial[sha]
            return httpx.Response(422, json={"detail": "more bytes than announced"})
        if len(have) == self.sizes[sha]:
            data = bytes(have)
            if self.refuse_whole or hashlib.sha256(data).hexdigest() != sha:
                self.refuse_whole = max(0, self.refuse_whole - 1)
                self.refusals += 1
                del self.partial[sha]
                return httpx.Response(422, json={"detail": "sha256 mismatch; partial discarded"})
            self.stored[sha] = data
            del self.partial[sha]
        return httpx.Response(204, headers={"Upload-Offset": str(len(have))})
