"""Clip upload over HTTP (docs/flywheel.md, "Upload"): content-addressed, idempotent,
resumable, in chunks of at most 1 MiB, lowest priority.

The protocol, per clip (the robot's key as a Bearer token, as model downloads have it,
``robot_agent.updater.download``):

1. ``POST /api/v1/robots/{robot_id}/clips`` ``{"sha256", "bytes", "meta"}`` → the server's
   offset (0 for a new clip), ``complete: true`` for one it has (nothing is sent), and
   ``requested: true`` for one a person asked for.
2. ``PATCH /api/v1/clips/{sha256}`` with ``Upload-Offset: K`` and ≤ 1 MiB → 204 with the new
   ``Upload-Offset``; the clip is stored when that offset is its size. ``409``: the server
   holds another offset (its ``Upload-Offset``), the robot goes on from there; ``422``: the
   server found the whole clip wrong and discarded it, the robot starts again from a POST
   (at most ``MAX_RESTARTS`` times, then it gives the clip up and says so in an event).
3. After a dropped connection the robot asks ``HEAD /api/v1/clips/{sha256}`` where the
   server stands and resumes from that offset (404: it knows nothing, POST again).

Priority: while a run is active only a clip a person requested gets bytes; the others are
announced (a POST, a few hundred bytes of JSON, at most once per ``ANNOUNCE_EVERY_S``) so
that the server lists them and a person can ask for one. Between runs everything goes,
requested first, then oldest first.

``ClipUploader.step()`` makes at most one HTTP request (bounded by ``TIMEOUT_S``) and returns
whether it made one; ``UploadWorker`` runs it on a thread of its own at the lowest CPU
priority, so the control loop never waits on the network.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import httpx

from robot_agent.clips.clipfile import file_sha256
from robot_agent.clips.store import ClipStore, EventSink, StoredClip

CHUNK_BYTES = 1 << 20  # [bytes] the contract's largest PATCH body (1 MiB)
TIMEOUT_S = 10.0  # [s] per request, as model downloads: a silent link counts as dropped
ANNOUNCE_EVERY_S = 30.0  # [s] during a run, each waiting clip is POSTed at most this often
RETRY_MIN_S = 1.0  # [s] first wait after a failed request (doubling) ...
RETRY_MAX_S = 60.0  # [s] ... up to this
MAX_RESTARTS = 3  # 422s for one clip before it is given up (a broken file stays broken)
IDLE_WAIT_S = 1.0  # [s] the worker looks for work this often when there is none
LOWEST_NICE = 19  # the uploader thread's CPU priority (Linux: per thread)


@dataclass
class _Session:
    """What the uploader knows of one clip on the server, this process."""

    offset: int | None = None  # the server's offset, when known
    ask_first: bool = False  # after a dropped link: HEAD before sending
    restarts: int = 0
    announced_s: float = -math.inf
    checked: bool = False  # the local file's sha256 was checked


class ClipUploader:
    def __init__(
        self,
        store: ClipStore,
        server: str,
        robot_id: int,
        robot_key: str,
        run_active: Callable[[], bool],
        *,
        transport: httpx.BaseTransport | None = None,
        chunk_bytes: int = CHUNK_BYTES,
        on_event: EventSink | None = None,
        clock: Callable[[], float] = time.monotonic,
        announce_every_s: float = ANNOUNCE_EVERY_S,
        max_restarts: int = MAX_RESTARTS,
    ) -> None:
        if not 1 <= chunk_bytes <= CHUNK_BYTES:
            raise ValueError(f"chunk_bytes must be 1 … {CHUNK_BYTES}, got {chunk_bytes}")
        self.store, self.robot_id, self.run_active = store, robot_id, run_active
        self.chunk_bytes, self.clock = chunk_bytes, clock
        self.announce_every_s, self.max_restarts = announce_every_s, max_restarts
        self.on_event = on_event or store.on_event
        self.client = httpx.Client(
            base_url=server.rstrip("/"),
            transport=transport,
            timeout=TIMEOUT_S,
            headers={"Authorization": f"Bearer {robot_key}", "Accept-Encoding": "identity"},
        )
        self._sessions: dict[str, _Session] = {}
        self._retry_at = -math.inf
        self._failures = 0
        self.last_error: str | None = None
        self.requests = 0  # HTTP requests made (tests, the robot's report)

    def close(self) -> None:
        self.client.close()

    # ---- one step ------------------------------------------------------------------------
    def step(self) -> bool:
        """At most one request; True when one was made."""
        now = self.clock()
        if now < self._retry_at:
            return False
        active = self.run_active()
        waiting = self.store.to_upload()
        for sha in self._sessions.keys() - {c.sha256 for c in waiting}:
            del self._sessions[sha]  # evicted or done meanwhile
        for clip in waiting:
            s = self._sessions.setdefault(clip.sha256, _Session())
            if active and not clip.requested:
                if now - s.announced_s >= self.announce_every_s:
                    return self._request(clip, s, self._post)
                continue
            if not s.checked and not self._check_file(clip, s):
                continue
            if s.offset is None:
                return self._request(clip, s, self._head if s.ask_first else self._post)
            return self._request(clip, s, self._patch)
        return False

    def _check_file(self, clip: StoredClip, s: _Session) -> bool:
        """Before the first byte: the file must still hash to its name."""
        path = self.store.path(clip.sha256)
        try:
            actual = file_sha256(path)
        except FileNotFoundError:
            self.store.remove(clip.sha256, "its file is gone")
            return False
        if actual != clip.sha256:
            self.store.remove(clip.sha256, f"its file hashes to {actual}: corrupt on disk")
            return False
        s.checked = True
        return True

    def _request(self, clip: StoredClip, s: _Session, call: Callable[..., None]) -> bool:
        self.requests += 1
        try:
            call(clip, s)
        except FileNotFoundError:  # evicted meanwhile
            self._sessions.pop(clip.sha256, None)
            return True
        except httpx.TransportError as exc:
            # a dropped link, mid-chunk or not: where the server stands is unknown now
            s.offset, s.ask_first = None, True
            self._failed(f"{type(exc).__name__}: {exc}")
            return True
        except _ServerError as exc:
            self._failed(str(exc))
            return True
        self._failures, self.last_error = 0, None
        return True

    def _failed(self, why: str) -> None:
        self.last_error = why
        self._retry_at = self.clock() + min(RETRY_MIN_S * 2**self._failures, RETRY_MAX_S)
        self._failures += 1

    # ---- the three requests ----------------------------------------------------------------
    def _post(self, clip: StoredClip, s: _Session) -> None:
        s.announced_s = self.clock()
        r = self.client.post(
            f"/api/v1/robots/{self.robot_id}/clips",
            json={"sha256": clip.sha256, "bytes": clip.bytes, "meta": clip.meta},
        )
        if r.status_code not in (200, 201):
            if r.status_code in (400, 409, 413, 422):
                # the server refuses this clip's record: sending it again will not help
                self._give_up(clip, f"the server refused the clip ({r.status_code}): {_text(r)}")
                return
            raise _ServerError(f"POST clip {clip.sha256[:12]}…: {r.status_code} {_text(r)}")
        body = _json(r)
        if body.get("requested") is not None:
            self.store.mark_requested(clip.sha256, bool(body["requested"]))
        if body.get("complete"):
            self._done(clip)
            return
        s.offset = _offset(body.get("offset", 0), clip, "the POST answer's offset")
        s.ask_first = False

    def _head(self, clip: StoredClip, s: _Session) -> None:
        r = self.client.head(f"/api/v1/clips/{clip.sha256}")
        s.ask_first = False
        if r.status_code == 404:
            return  # the server knows nothing of it: POST next
        if r.status_code != 200:
            raise _ServerError(f"HEAD clip {clip.sha256[:12]}…: {r.status_code}")
        offset = _offset(r.headers.get("upload-offset"), clip, "HEAD's Upload-Offset")
        # all the bytes there: the POST says whether the server kept the clip
        s.offset = None if offset >= clip.bytes else offset

    def _patch(self, clip: StoredClip, s: _Session) -> None:
        assert s.offset is not None
        if s.offset >= clip.bytes:
            s.offset = None  # nothing left to send: the POST says whether it is complete
            return
        with self.store.path(clip.sha256).open("rb") as f:
            f.seek(s.offset)
            chunk = f.read(min(self.chunk_bytes, clip.bytes - s.offset))
        r = self.client.patch(
            f"/api/v1/clips/{clip.sha256}",
            content=chunk,
            headers={
                "Upload-Offset": str(s.offset),
                "Content-Type": "application/octet-stream",
            },
        )
        if r.status_code in (200, 204):
            s.offset = _offset(r.headers.get("upload-offset"), clip, "PATCH's Upload-Offset")
            if s.offset == clip.bytes:
                self._done(clip)  # the server checked the whole clip and stored it
            return
        if r.status_code == 409:
            s.offset = _offset(r.headers.get("upload-offset"), clip, "409's Upload-Offset")
            return
        if r.status_code == 422:
            s.restarts += 1
            s.offset = None  # the server discarded the partial: from the POST again
            if s.restarts > self.max_restarts:
                self._give_up(
                    clip, f"the server refused the whole clip {s.restarts} times: {_text(r)}"
                )
            return
        if r.status_code in (404, 410):
            s.offset = None  # the server forgot the upload: POST again
            return
        raise _ServerError(f"PATCH clip {clip.sha256[:12]}…: {r.status_code} {_text(r)}")

    def _done(self, clip: StoredClip) -> None:
        self.store.mark_uploaded(clip.sha256)
        self._sessions.pop(clip.sha256, None)

    def _give_up(self, clip: StoredClip, reason: str) -> None:
        self.store.mark_failed(clip.sha256, reason)
        self._sessions.pop(clip.sha256, None)
        self.on_event(
            "clip_upload_failed",
            "error",
            {"sha256": clip.sha256, "trigger": clip.trigger, "run_id": clip.run_id,
             "reason": reason[:500]},
        )  # fmt: skip


class _ServerError(RuntimeError):
    """An answer that trying again later may cure (5xx, 401 while a key is being fixed)."""


def _text(r: httpx.Response) -> str:
    try:
        return r.text[:300]
    except (httpx.ResponseNotRead, UnicodeDecodeError):
        return ""


def _json(r: httpx.Response) -> dict[str, Any]:
    try:
        body = r.json()
    except ValueError as exc:
        raise _ServerError(f"the server's answer is not JSON: {_text(r)!r}") from exc
    if not isinstance(body, dict):
        raise _ServerError(f"the server's answer is not a JSON object: {body!r}")
    return body


def _offset(value: Any, clip: StoredClip, what: str) -> int:
    try:
        offset = int(value)
    except (TypeError, ValueError):
        raise _ServerError(f"{what} is not a number: {value!r}") from None
    if not 0 <= offset <= clip.bytes:
        raise _ServerError(f"{what} {offset} lies outside the clip's {clip.bytes} bytes")
    return offset


class UploadWorker:
    """``ClipUploader.step`` on a daemon thread at the lowest CPU priority, until ``close``.
    ``wake()`` (a new clip, a person's request) makes it look at once."""

    def __init__(self, uploader: ClipUploader, idle_wait_s: float = IDLE_WAIT_S) -> None:
        self.uploader = uploader
        self.idle_wait_s = idle_wait_s
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clip-upload", daemon=True)

    def start(self) -> UploadWorker:
        self._thread.start()
        return self

    def wake(self) -> None:
        self._wake.set()

    def close(self, timeout_s: float = TIMEOUT_S + 1.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self.uploader.close()

    def _run(self) -> None:
        with contextlib.suppress(OSError, AttributeError):  # not Linux, or not permitted
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LOWEST_NICE)
        while not self._stop.is_set():
            try:
                worked = self.uploader.step()
            except Exception as exc:  # a bug must not kill uploads for good; it is reported
                self.uploader.last_error = f"{type(exc).__name__}: {exc}"
                worked = False
            if not worked:
                self._wake.wait(self.idle_wait_s)
                self._wake.clear()
