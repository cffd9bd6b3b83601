"""The download: resumes with Range + If-Range after a dropped link, restarts (never
splices) when the server ignores Range, changes the file or answers a range wrongly, and
checks size and sha256 against the deploy."""

from __future__ import annotations

import hashlib
from pathlib import Path

import httpx
import pytest

from robot_agent.updater.download import DownloadError, Fetch, Outcome, download, download_once
from tests.robot_agent.updater.ota_fixtures import ROBOT_KEY, PackageServer, ServerMode

BODY = bytes((i * 7919) % 251 for i in range(10_000))  # no two 1 KB chunks alike
OTHER = bytes((i * 104729) % 241 for i in range(10_000))  # the same size, other bytes


def fetch(dest: Path, body: bytes = BODY, key: str = ROBOT_KEY) -> Fetch:
    return Fetch("/pkg", dest, len(body), hashlib.sha256(body).hexdigest(), key)


def run(server: PackageServer, f: Fetch, etag: str | None = None, attempts: int = 5) -> Outcome:
    etags: list[str | None] = []
    with httpx.Client(base_url=server.base_url, timeout=5) as client:
        return download(
            client,
            f,
            etag,
            on_etag=etags.append,
            progress=lambda done, total: None,
            cancelled=lambda: False,
            attempts=attempts,
            backoff_s=0.0,
        )


@pytest.fixture
def serve():
    servers: list[PackageServer] = []

    def make(mode: ServerMode | None = None, body: bytes = BODY) -> PackageServer:
        servers.append(PackageServer({"/pkg": body}, mode))
        return servers[-1]

    yield make
    for s in servers:
        s.close()


def test_a_dropped_link_resumes_with_range_and_if_range(serve, tmp_path) -> None:
    server = serve(ServerMode(drop_after_bytes=4096))
    out = run(server, fetch(tmp_path / "p.part"))
    assert (tmp_path / "p.part").read_bytes() == BODY
    assert [r.status for r in server.requests] == [200, 206]
    second = server.requests[1].headers
    assert second["range"] == "bytes=4096-" and second["if-range"] == out.etag
    assert out.resumed_at == [4096] and out.restarts == 0


def test_a_partial_file_from_before_a_restart_is_continued(serve, tmp_path) -> None:
    server = serve(ServerMode(drop_after_bytes=3000))
    dest = tmp_path / "p.part"
    with pytest.raises(DownloadError, match=r"dropped|ended at byte"):
        run(server, fetch(dest), attempts=1)
    assert dest.stat().st_size == 3000
    etag = server.etag(BODY)
    out = run(server, fetch(dest), etag=etag)  # the journal's ETag, a new process
    assert dest.read_bytes() == BODY and out.resumed_at == [3000]


def test_a_server_that_ignores_range_restarts_from_zero(serve, tmp_path) -> None:
    server = serve(ServerMode(drop_after_bytes=4096, ignore_range=True))
    out = run(server, fetch(tmp_path / "p.part"))
    assert (tmp_path / "p.part").read_bytes() == BODY  # a 200 after a range: not appended
    assert [r.status for r in server.requests] == [200, 200]
    assert out.restarts == 1 and out.resumed_at == []


def test_a_changed_file_is_never_spliced(serve, tmp_path) -> None:
    """The server's file changes between the drop and the resume: If-Range no longer
    matches, the new file comes whole, and it is not the deploy's: refused, not joined."""
    server = serve(ServerMode(drop_after_bytes=4096, replace_after=1, replacement=OTHER))
    dest = tmp_path / "p.part"
    with pytest.raises(DownloadError, match="not the deploy's") as err:
        run(server, fetch(dest))
    assert not err.value.retry
    assert [r.status for r in server.requests] == [200, 200]
    assert dest.stat().st_size == 0  # neither half kept


def test_an_etag_change_restarts_and_finishes(serve, tmp_path) -> None:
    server = serve(ServerMode(drop_after_bytes=4096, change_etag_after=1))
    out = run(server, fetch(tmp_path / "p.part"))
    assert (tmp_path / "p.part").read_bytes() == BODY
    assert [r.status for r in server.requests] == [200, 200] and out.restarts == 1
    assert out.etag != server.requests[1].headers["if-range"]


def test_a_wrong_206_is_not_appended(serve, tmp_path) -> None:
    server = serve(ServerMode(drop_after_bytes=4096, bad_206=True))
    out = run(server, fetch(tmp_path / "p.part"))
    assert (tmp_path / "p.part").read_bytes() == BODY
    assert [r.status for r in server.requests] == [200, 206, 200] and out.restarts == 1


def test_size_and_sha256_are_checked_against_the_deploy(serve, tmp_path) -> None:
    server = serve()
    with pytest.raises(DownloadError, match="not the deploy's"):
        run(server, Fetch("/pkg", tmp_path / "a", len(BODY), "0" * 64, ROBOT_KEY))
    with pytest.raises(DownloadError, match="more than the deploy's 9999 bytes"):
        run(server, Fetch("/pkg", tmp_path / "b", len(BODY) - 1, "0" * 64, ROBOT_KEY))
    with pytest.raises(DownloadError, match="ended at byte 10000 of 10001"):
        run(server, Fetch("/pkg", tmp_path / "c", len(BODY) + 1, "0" * 64, ROBOT_KEY), attempts=1)


def test_a_refused_key_is_not_retried(serve, tmp_path) -> None:
    server = serve()
    with pytest.raises(DownloadError, match="answered 401") as err:
        run(server, fetch(tmp_path / "p", key="wrong"))
    assert not err.value.retry and len(server.requests) == 1


def test_a_complete_checked_file_is_not_downloaded_again(serve, tmp_path) -> None:
    server = serve()
    dest = tmp_path / "p"
    dest.write_bytes(BODY)
    with httpx.Client(base_url=server.base_url) as client:
        download_once(
            client,
            fetch(dest),
            '"x"',
            Outcome(None),
            on_etag=lambda e: None,
            progress=lambda a, b: None,
            cancelled=lambda: False,
        )
    assert server.requests == []
