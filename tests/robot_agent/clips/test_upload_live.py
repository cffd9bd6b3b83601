"""The robot's uploader against the real fleet server (app/, over a live socket): a clip from
a simulated intervention goes up in chunks, the server verifies and lists it, and a second
announcement (a robot that lost its index) is told it is complete; a person's request reaches the robot in the POST answer
and lets a requested clip go up during a run."""

from __future__ import annotations

from pathlib import Path

import httpx

from robot_agent.clips.clipfile import build_clip
from robot_agent.clips.store import INDEX_FILE, ClipStore
from robot_agent.clips.upload import ClipUploader
from tests.fleet import Fleet, LiveServer
from tests.robot_agent.clips.clip_helpers import clip_bytes
from tests.robot_agent.clips.test_upload import Clock, _drain


def _store_with(tmp_path: Path, robot_id: int, n: int) -> tuple[ClipStore, list]:
    store = ClipStore(tmp_path / "clips")
    entries = []
    for i in range(n):
        _, clip = clip_bytes(start_s=float(i))
        meta = clip.meta.model_copy(update={"robot_id": robot_id})
        entry = store.add(build_clip(meta, clip.jpegs), meta)
        assert entry is not None
        entries.append(entry)
    return store, entries


def test_a_clip_goes_up_to_the_real_server_and_is_listed(fleet: Fleet, tmp_path: Path) -> None:
    store, (entry,) = _store_with(tmp_path, fleet.robot_id, 1)
    with LiveServer(fleet.settings) as server:
        up = ClipUploader(
            store, server.http, fleet.robot_id, fleet.robot_key, lambda: False, chunk_bytes=4096
        )
        clock = Clock()
        up.clock = clock
        try:
            _drain(up, clock)
            assert up.last_error is None and store.get(entry.sha256).uploaded  # type: ignore[union-attr]
            viewer = fleet.auth("viewer")
            got = httpx.get(f"{server.http}/api/v1/clips/{entry.sha256}", headers=viewer)
            assert got.status_code == 200, got.text
            assert got.json()["trigger"] == "capture"
            down = httpx.get(f"{server.http}/api/v1/clips/{entry.sha256}/download", headers=viewer)
            assert down.content == store.path(entry.sha256).read_bytes()
            # a robot whose index was lost announces it again: the server says complete,
            # and nothing more is sent
            (tmp_path / "clips" / INDEX_FILE).unlink()
            again = ClipStore(tmp_path / "clips")
            assert not again.get(entry.sha256).uploaded  # type: ignore[union-attr]
            up2 = ClipUploader(again, server.http, fleet.robot_id, fleet.robot_key, lambda: False)
            _drain(up2, clock)
            up2.close()
            assert up2.requests == 1 and again.get(entry.sha256).uploaded  # type: ignore[union-attr]
        finally:
            up.close()


def test_a_requested_clip_goes_up_during_a_run(fleet: Fleet, tmp_path: Path) -> None:
    store, (a, b) = _store_with(tmp_path, fleet.robot_id, 2)
    with LiveServer(fleet.settings) as server:
        up = ClipUploader(store, server.http, fleet.robot_id, fleet.robot_key, lambda: True)
        clock = Clock()
        up.clock = clock
        try:
            _drain(up, clock)  # a run is on: both announced, no bytes
            assert not store.get(a.sha256).uploaded and not store.get(b.sha256).uploaded  # type: ignore[union-attr]
            agro = fleet.auth("agronomist")
            r = httpx.post(f"{server.http}/api/v1/clips/{b.sha256}/request", headers=agro)
            assert r.status_code == 200, r.text
            clock.t += 31.0  # the next announcement learns of the request
            _drain(up, clock)
            assert store.get(b.sha256).requested and store.get(b.sha256).uploaded  # type: ignore[union-attr]
            assert not store.get(a.sha256).uploaded  # type: ignore[union-attr]
        finally:
            up.close()
