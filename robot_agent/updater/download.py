"""Download a model package into a staging file, resumably, never splicing two versions.

A partial file is continued with ``Range: bytes=N-`` and ``If-Range: <etag>`` (RFC 9110
§13.1.5): the server sends the rest (206) only while the file is the one it had when the
download began; otherwise it sends the whole new file (200) and the download restarts from
byte 0 into a truncated file. Without an ETag nothing is resumed, since nothing proves the
two halves belong together. The size and sha256 are checked against the deploy before the
package is opened. Synchronous (httpx); the updater runs it on its worker thread.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from robot_agent.updater.store import COPY_CHUNK_BYTES, file_sha256, write_chunk

TIMEOUT_S = 10.0  # per read: a link that stays silent this long is treated as dropped
_CONTENT_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")


class DownloadError(RuntimeError):
    """The download failed; ``retry`` says whether trying again could help."""

    def __init__(self, message: str, *, retry: bool) -> None:
        super().__init__(message)
        self.retry = retry


class DownloadCancelledError(RuntimeError):
    """The updater asked the download to stop (a newer deploy)."""


@dataclass(frozen=True)
class Fetch:
    """What to download and how to check it."""

    url: str  # relative to the client's base URL
    dest: Path
    expected_bytes: int
    expected_sha256: str
    robot_key: str


@dataclass
class Outcome:
    etag: str | None
    restarts: int = 0  # times the file was truncated and started again (200, new ETag, …)
    resumed_at: list[int] = field(default_factory=list)  # offsets a ranged request continued from


def _truncate(path: Path) -> None:
    with path.open("wb") as f:
        f.flush()
        os.fsync(f.fileno())


def download_once(
    client: httpx.Client,
    fetch: Fetch,
    etag: str | None,
    outcome: Outcome,
    *,
    on_etag: Callable[[str | None], None],
    progress: Callable[[int, int], None],
    cancelled: Callable[[], bool],
) -> None:
    """One request; returns when ``dest`` holds the whole, checked file, else raises."""
    dest, total = fetch.dest, fetch.expected_bytes
    if not dest.exists():
        _truncate(dest)
    have = dest.stat().st_size
    if have > total or (have > 0 and etag is None):
        _truncate(dest)  # longer than the package, or no validator to resume against
        outcome.restarts += have > total
        have = 0
    if have == total:
        if file_sha256(dest) == fetch.expected_sha256:
            return
        _truncate(dest)
        outcome.restarts += 1
        have = 0
    # identity: a range counts bytes of the file itself, not of a compressed rendering
    headers = {"Authorization": f"Bearer {fetch.robot_key}", "Accept-Encoding": "identity"}
    if have > 0 and etag is not None:
        headers["Range"] = f"bytes={have}-"
        headers["If-Range"] = etag
    try:
        with client.stream("GET", fetch.url, headers=headers) as r:
            new_etag = r.headers.get("etag")
            if r.status_code == 206 and have > 0:
                m = _CONTENT_RANGE.fullmatch(r.headers.get("content-range", ""))
                if m is None or int(m.group(1)) != have or new_etag != etag:
                    # a server that answers a range it was not asked for, or with another
                    # file's ETag: nothing it sends can be joined to what we have
                    _truncate(dest)
                    outcome.restarts += 1
                    raise DownloadError(
                        f"the server answered bytes={have}- with {r.headers.get('content-range')!r} "
                        f"and ETag {new_etag!r} (ours {etag!r}); restarting from byte 0",
                        retry=True,
                    )
                outcome.resumed_at.append(have)
            elif r.status_code == 200:
                if have > 0:
                    outcome.restarts += 1  # the server ignores Range, or the file changed
                _truncate(dest)
                have = 0
                on_etag(new_etag)  # journalled before any byte is written under it
            elif r.status_code == 416:
                _truncate(dest)
                outcome.restarts += 1
                raise DownloadError("the server refused the range (416); restarting", retry=True)
            elif r.status_code in (401, 403, 404, 410):
                raise DownloadError(
                    f"the server answered {r.status_code} for {fetch.url}: "
                    f"{r.read()[:200].decode(errors='replace')}",
                    retry=False,
                )
            else:
                raise DownloadError(
                    f"the server answered {r.status_code} for {fetch.url}", retry=True
                )
            with dest.open("r+b") as f:
                f.seek(have)
                try:
                    # as the bytes arrive (a chunk size would buffer them, and a dropped
                    # link would lose what the buffer held)
                    for chunk in r.iter_raw():
                        if cancelled():
                            raise DownloadCancelledError("cancelled")
                        if have + len(chunk) > total:
                            raise DownloadError(
                                f"the server sent more than the deploy's {total} bytes",
                                retry=False,
                            )
                        write_chunk(f, chunk)
                        have += len(chunk)
                        progress(have, total)
                finally:
                    f.flush()
                    os.fsync(f.fileno())
    except httpx.HTTPError as exc:
        raise DownloadError(
            f"the link dropped at byte {dest.stat().st_size} of {total}: {type(exc).__name__} {exc}",
            retry=True,
        ) from exc
    if have != total:
        raise DownloadError(f"the server's answer ended at byte {have} of {total}", retry=True)
    digest = hashlib.sha256()
    with dest.open("rb") as f:
        while block := f.read(COPY_CHUNK_BYTES):
            digest.update(block)
    if digest.hexdigest() != fetch.expected_sha256:
        resumed = bool(outcome.resumed_at)
        _truncate(dest)
        outcome.restarts += 1
        raise DownloadError(
            f"the downloaded {total} bytes hash to {digest.hexdigest()[:12]}…, the deploy says "
            f"{fetch.expected_sha256[:12]}…"
            + (
                "; restarting from byte 0" if resumed else ": the server's file is not the deploy's"
            ),
            retry=resumed,
        )


def download(
    client: httpx.Client,
    fetch: Fetch,
    etag: str | None,
    *,
    on_etag: Callable[[str | None], None],
    progress: Callable[[int, int], None],
    cancelled: Callable[[], bool],
    attempts: int = 5,
    backoff_s: float = 0.5,
    sleep: Callable[[float], None] = time.sleep,
) -> Outcome:
    """Download until ``fetch.dest`` holds the checked file; DownloadError after
    ``attempts`` tries that could have helped, or at once for one that cannot."""
    outcome = Outcome(etag)
    current = {"etag": etag}

    def remember(e: str | None) -> None:
        current["etag"] = e
        on_etag(e)

    for attempt in range(attempts):
        try:
            download_once(
                client,
                fetch,
                current["etag"],
                outcome,
                on_etag=remember,
                progress=progress,
                cancelled=cancelled,
            )
            outcome.etag = current["etag"]
            return outcome
        except DownloadError as exc:
            if not exc.retry or attempt == attempts - 1:
                raise
            if cancelled():
                raise DownloadCancelledError("cancelled") from exc
            sleep(min(backoff_s * 2**attempt, 10.0))
    raise AssertionError("unreachable")
