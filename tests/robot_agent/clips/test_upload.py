"""The uploader against docs/flywheel.md's protocol (tests/robot_agent/clips/contract_server):
chunks of at most 1 MiB with the robot's key; a 409 with another offset, a link dropped
mid-chunk and a 422 are survived; a clip the server has sends nothing; while a run is active
only a requested clip gets bytes; the worker thread uploads by itself."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robot_agent.clips.clipfile import CommandRecord, EstimateRecord, OdometryRecord
from robot_agent.clips.recorder import ClipRecorder, Trigger
from robot_agent.clips.ring import ClipFrame, encode_jpeg
from robot_agent.clips.store import ClipStore, StoredClip
from robot_agent.clips.upload import (
    ANNOUNCE_EVERY_S,
    CHUNK_BYTES,
    ClipUploader,
    UploadWorker,
)
from tests.robot_agent.clips.clip_helpers import clip_bytes, context
from tests.robot_agent.clips.contract_server import ROBOT_ID, ROBOT_KEY, ContractServer
from tests.robot_agent.clips.test_store import Events
from tests.waiting import until

SERVER = "http://fleet.test"
SMALL_CHUNK = 4096  # a test clip (~16 KB) then goes in several chunks


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _setup(
    tmp_path: Path, n: int = 1, run_active: bool = False, chunk: int = SMALL_CHUNK
) -> tuple[ClipStore, ContractServer, ClipUploader, Clock, list[StoredClip], Events]:
    events = Events()
    store = ClipStore(tmp_path / "clips", on_event=events)
    entries = []
    for i in range(n):
        data, clip = clip_bytes(start_s=float(i))
        entry = store.add(data, clip.meta)
        assert entry is not None
        entries.append(entry)
    server = ContractServer()
    clock = Clock()
    active = {"on": run_active}
    up = ClipUploader(
        store,
        SERVER,
        ROBOT_ID,
        ROBOT_KEY,
        lambda: active["on"],
        transport=server.transport(),
        chunk_bytes=chunk,
        clock=clock,
    )
    up.active = active  # type: ignore[attr-defined]  # the test flips it
    return store, server, up, clock, entries, events


def _drain(up: ClipUploader, clock: Clock, steps: int = 200) -> int:
    """Step until the uploader has nothing to do (waiting out its back-off); the steps."""
    done = 0
    for _ in range(steps):
        if up.step():
            done += 1
            continue
        if up.last_error is None:
            return done
        clock.t += 61.0  # past any back-off
    raise AssertionError("the uploader never settled")


def test_a_clip_goes_up_in_chunks_with_the_robot_key_and_is_marked(tmp_path: Path) -> None:
    store, server, up, clock, (entry,), _ = _setup(tmp_path)
    _drain(up, clock)
    assert server.stored[entry.sha256] == store.path(entry.sha256).read_bytes()
    assert store.get(entry.sha256).uploaded  # type: ignore[union-attr]
    assert server.meta[entry.sha256] == entry.meta and "frames" not in entry.meta
    patches = server.patches()
    assert len(patches) == -(-entry.bytes // SMALL_CHUNK)
    assert [off for off, _ in patches] == list(range(0, entry.bytes, SMALL_CHUNK))
    assert all(n <= SMALL_CHUNK for _, n in patches)
    # idempotent: nothing more to do, and a second robot process sends nothing either
    assert not up.step()
    again = ClipStore(tmp_path / "clips")
    again.mark_uploaded(entry.sha256)
    assert again.to_upload() == []


def test_chunks_are_at_most_one_mebibyte(tmp_path: Path) -> None:
    """A clip of 320x240 noise frames is over 1 MiB: it goes in chunks of CHUNK_BYTES."""
    rng = np.random.default_rng(0)
    rec = ClipRecorder(before_s=10.0, after_s=0.0, max_clip_s=10.0)
    for i in range(40):
        img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
        rec.add_frame(
            ClipFrame(
                i / 10,
                encode_jpeg(img),
                320,
                240,
                EstimateRecord(
                    heading_deg=0, distance_ratio=0.5, sigma_heading_deg=1, sigma_ratio=0.1,
                    initialised=True,
                ),
                CommandRecord(speed_mps=0.5, yaw_rate_radps=0.0),
                OdometryRecord(distance_m=0.0, speed_mps=0.5),
                "nominal",
                "m",
            )
        )  # fmt: skip
    rec.trigger(Trigger("capture", 3.9, 0.0), context())
    (clip,) = rec.flush()
    store = ClipStore(tmp_path)
    entry = store.add(clip.data(), clip.meta)
    assert entry is not None and entry.bytes > CHUNK_BYTES
    server = ContractServer()
    up = ClipUploader(
        store, SERVER, ROBOT_ID, ROBOT_KEY, lambda: False, transport=server.transport()
    )
    _drain(up, Clock())
    sizes = [n for _, n in server.patches()]
    assert max(sizes) == CHUNK_BYTES and len(sizes) == -(-entry.bytes // CHUNK_BYTES)
    assert entry.sha256 in server.stored


def test_a_409_resumes_from_the_servers_offset(tmp_path: Path) -> None:
    _, server, up, clock, (entry,), _ = _setup(tmp_path)
    for _ in range(3):  # POST, then two chunks
        up.step()
    server.conflict_to = SMALL_CHUNK  # the server lost the second chunk
    _drain(up, clock)
    offsets = [off for off, _ in server.patches()]
    assert offsets[:4] == [0, SMALL_CHUNK, 2 * SMALL_CHUNK, SMALL_CHUNK]  # 409, then from there
    assert server.stored[entry.sha256] == up.store.path(entry.sha256).read_bytes()


def test_a_link_dropped_mid_chunk_resumes_where_the_server_stands(tmp_path: Path) -> None:
    _, server, up, clock, (entry,), _ = _setup(tmp_path)
    up.step()  # POST
    up.step()  # chunk 0
    server.drop_mid_chunk = True
    assert up.step() and up.last_error is not None and "ReadError" in up.last_error
    assert not up.step()  # backing off
    clock.t += 1.5
    up.step()  # HEAD: the server holds 1.5 chunks
    assert server.calls[-1][0] == "HEAD"
    up.step()
    assert server.patches()[-1][0] == SMALL_CHUNK + SMALL_CHUNK // 2
    _drain(up, clock)
    assert server.stored[entry.sha256] == up.store.path(entry.sha256).read_bytes()
    assert up.store.get(entry.sha256).uploaded  # type: ignore[union-attr]


def test_a_422_restarts_the_clip_from_the_beginning(tmp_path: Path) -> None:
    _, server, up, clock, (entry,), events = _setup(tmp_path)
    server.refuse_whole = 1
    _drain(up, clock)
    assert server.refusals == 1 and entry.sha256 in server.stored
    posts = [c for c in server.calls if c[0] == "POST"]
    assert len(posts) == 2  # begun again after the 422
    offsets = [off for off, _ in server.patches()]
    assert offsets.count(0) == 2 and sum(n for _, n in server.patches()) == 2 * entry.bytes
    assert events.seen == []


def test_a_clip_refused_again_and_again_is_given_up_with_an_event(tmp_path: Path) -> None:
    store, server, up, clock, (entry,), events = _setup(tmp_path)
    up.max_restarts = 1
    server.refuse_whole = 5
    _drain(up, clock)
    assert server.refusals == 2 and entry.sha256 not in server.stored
    assert store.get(entry.sha256).failed  # type: ignore[union-attr]
    assert events.names() == ["clip_upload_failed"]
    assert events.seen[0][2]["sha256"] == entry.sha256


def test_a_clip_the_server_has_sends_nothing(tmp_path: Path) -> None:
    store, server, up, clock, (entry,), _ = _setup(tmp_path)
    data = store.path(entry.sha256).read_bytes()
    server.stored[entry.sha256], server.sizes[entry.sha256] = data, len(data)
    _drain(up, clock)
    assert [c[0] for c in server.calls] == ["POST"] and server.patches() == []
    assert store.get(entry.sha256).uploaded  # type: ignore[union-attr]


def test_while_a_run_is_active_only_a_requested_clip_gets_bytes(tmp_path: Path) -> None:
    store, server, up, clock, (a, b), _ = _setup(tmp_path, n=2, run_active=True)
    _drain(up, clock)
    assert [c[0] for c in server.calls] == ["POST", "POST"]  # announced, no bytes
    assert server.patches() == [] and not up.step()
    clock.t += ANNOUNCE_EVERY_S - 1
    assert not up.step()  # not announced again so soon
    server.requested.add(b.sha256)  # a person asks for b from the tablet
    clock.t += 1
    _drain(up, clock)
    assert store.get(b.sha256).requested  # type: ignore[union-attr]
    assert b.sha256 in server.stored and a.sha256 not in server.stored
    up.active["on"] = False  # type: ignore[attr-defined]  # the run ended
    _drain(up, clock)
    assert a.sha256 in server.stored


def test_a_wrong_key_backs_off_and_sends_no_bytes(tmp_path: Path) -> None:
    store, server, _, clock, (entry,), _ = _setup(tmp_path)
    up = ClipUploader(
        store, SERVER, ROBOT_ID, "wrong", lambda: False, transport=server.transport(), clock=clock
    )
    assert up.step() and "401" in (up.last_error or "")
    assert not up.step()  # waits before trying again
    assert server.stored == {} and not store.get(entry.sha256).uploaded  # type: ignore[union-attr]


def test_a_corrupt_local_clip_is_dropped_with_an_event_not_sent(tmp_path: Path) -> None:
    store, server, up, clock, (entry,), events = _setup(tmp_path)
    path = store.path(entry.sha256)
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    _drain(up, clock)
    assert server.calls == [] and store.get(entry.sha256) is None
    assert events.names() == ["clip_lost"] and "corrupt" in events.seen[0][2]["reason"]


def test_the_worker_thread_uploads_by_itself(tmp_path: Path) -> None:
    store, server, _, _, (entry,), _ = _setup(tmp_path)
    up = ClipUploader(
        store, SERVER, ROBOT_ID, ROBOT_KEY, lambda: False, transport=server.transport()
    )
    worker = UploadWorker(up, idle_wait_s=0.05).start()
    try:
        assert until(lambda: entry.sha256 in server.stored, timeout_s=10.0)
    finally:
        worker.close()
    assert store.get(entry.sha256).uploaded  # type: ignore[union-attr]
