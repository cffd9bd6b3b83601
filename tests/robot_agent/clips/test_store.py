"""The clip folder: the quota evicts uploaded clips first, then the oldest unrequested, then
requested ones, and says so in an event for each clip the server does not have; the index
survives a restart and is reconciled with the files a crash left."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cropfollow.messages import EventBody
from robot_agent.clips.clipfile import write_atomic
from robot_agent.clips.store import INDEX_FILE, ClipStore
from robot_agent.fleet import FleetReporter
from robot_agent.link import Outbox
from tests.robot_agent.clips.clip_helpers import clip_bytes


class Events:
    def __init__(self) -> None:
        self.seen: list[tuple[str, str, dict[str, Any]]] = []

    def __call__(self, name: str, level: str, detail: dict[str, Any]) -> None:
        self.seen.append((name, level, detail))

    def names(self) -> list[str]:
        return [n for n, _, _ in self.seen]


def _clips(n: int) -> list[tuple[bytes, Any]]:
    return [clip_bytes(start_s=float(i)) for i in range(n)]


def test_a_clip_is_kept_by_its_sha256_and_listed(tmp_path: Path) -> None:
    (data, clip), = _clips(1)  # fmt: skip
    store = ClipStore(tmp_path, quota_bytes=10 * len(data))
    entry = store.add(data, clip.meta)
    assert entry is not None and store.path(entry.sha256).read_bytes() == data
    assert store.add(data, clip.meta) == entry and len(store.entries()) == 1  # once
    assert entry.meta["trigger"] == "capture" and "frames" not in entry.meta
    assert store.used_bytes() == len(data)


def test_the_quota_evicts_uploaded_then_oldest_unrequested_then_requested(tmp_path: Path) -> None:
    clips = _clips(6)
    size = max(len(d) for d, _ in clips)
    events = Events()
    store = ClipStore(tmp_path, quota_bytes=4 * size, on_event=events)
    a, b, c, d = (store.add(data, clip.meta) for data, clip in clips[:4])
    assert a and b and c and d
    store.mark_requested(a.sha256)  # the oldest, but a person wants it
    store.mark_uploaded(c.sha256)  # the server has this one
    store.add(clips[4][0], clips[4][1].meta)  # full: the uploaded one goes first, silently
    assert store.get(c.sha256) is None and not store.path(c.sha256).exists()
    assert events.seen == []
    store.add(
        clips[5][0], clips[5][1].meta
    )  # then the oldest unrequested (b), with an event saying so
    kept = [e.sha256 for e in store.entries()]
    assert b.sha256 not in kept and a.sha256 in kept and d.sha256 in kept
    ((name, level, detail),) = events.seen
    assert (name, level) == ("clip_evicted", "warning")
    assert detail["sha256"] == b.sha256 and detail["run_id"] == "run-1"
    assert detail["trigger"] == "capture" and detail["requested"] is False
    assert "quota" in detail["reason"] and "not uploaded" in detail["reason"]
    # a smaller quota on restart: the unrequested go before the requested one
    events2 = Events()
    smaller = ClipStore(tmp_path, quota_bytes=size, on_event=events2)
    assert [e.sha256 for e in smaller.entries()] == [a.sha256]
    assert all(n == "clip_evicted" for n in events2.names()) and len(events2.seen) == 3


def test_a_clip_larger_than_the_quota_is_not_kept_and_reported(tmp_path: Path) -> None:
    (data, clip), = _clips(1)  # fmt: skip
    events = Events()
    store = ClipStore(tmp_path, quota_bytes=len(data) - 1, on_event=events)
    assert store.add(data, clip.meta) is None and store.entries() == []
    assert events.names() == ["clip_dropped"]


def test_a_restart_keeps_the_index_and_the_upload_states(tmp_path: Path) -> None:
    clips = _clips(3)
    store = ClipStore(tmp_path)
    entries = [store.add(data, clip.meta) for data, clip in clips]
    assert all(entries)
    store.mark_uploaded(entries[0].sha256)  # type: ignore[union-attr]
    store.mark_requested(entries[2].sha256)  # type: ignore[union-attr]
    store.mark_failed(entries[1].sha256, "refused")  # type: ignore[union-attr]
    again = ClipStore(tmp_path)
    assert again.entries() == store.entries()
    assert [e.sha256 for e in again.to_upload()] == [entries[2].sha256]  # type: ignore[union-attr]
    on_disk = json.loads((tmp_path / INDEX_FILE).read_text())
    assert [c["sha256"] for c in on_disk["clips"]] == [e.sha256 for e in entries]  # type: ignore[union-attr]


def test_requested_clips_upload_first_then_oldest(tmp_path: Path) -> None:
    store = ClipStore(tmp_path)
    entries = [store.add(data, clip.meta) for data, clip in _clips(3)]
    store.mark_requested(entries[2].sha256)  # type: ignore[union-attr]
    order = [e.sha256 for e in store.to_upload()]
    assert order == [entries[i].sha256 for i in (2, 0, 1)]  # type: ignore[union-attr]


def test_opening_reconciles_the_folder_with_its_index(tmp_path: Path) -> None:
    clips = _clips(3)
    store = ClipStore(tmp_path)
    kept = store.add(clips[0][0], clips[0][1].meta)
    gone = store.add(clips[1][0], clips[1][1].meta)
    assert kept and gone
    store.path(gone.sha256).unlink()  # lost (not uploaded): reported
    orphan = write_atomic(tmp_path, clips[2][0])  # a crash before the index was written
    (tmp_path / ".part-deadbeef").write_bytes(b"half a clip")
    (tmp_path / ("1" * 64 + ".cfclip")).write_bytes(b"junk")  # corrupt: removed, reported
    events = Events()
    again = ClipStore(tmp_path, on_event=events)
    assert [e.sha256 for e in again.entries()] == [kept.sha256, orphan.name[:64]]
    assert sorted(events.names()) == ["clip_corrupt", "clip_missing"]
    assert not (tmp_path / ".part-deadbeef").exists()
    assert not (tmp_path / ("1" * 64 + ".cfclip")).exists()
    # a broken index is rebuilt from the clips, and said so
    (tmp_path / INDEX_FILE).write_text("{ not json")
    events = Events()
    rebuilt = ClipStore(tmp_path, on_event=events)
    assert {e.sha256 for e in rebuilt.entries()} == {kept.sha256, orphan.name[:64]}
    assert events.names() == ["clip_index_rebuilt"]


def test_an_eviction_reaches_the_fleet_as_an_event_in_the_outbox(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    (a_data, a), (b_data, b) = _clips(2)
    store = ClipStore(
        tmp_path / "clips",
        quota_bytes=max(len(a_data), len(b_data)) + 10,
        on_event=lambda name, level, detail: fleet.event(name, detail, level),
    )
    first = store.add(a_data, a.meta)
    store.add(b_data, b.meta)
    (event,) = [e.body for e in outbox.pending() if isinstance(e.body, EventBody)]
    assert event.name == "clip_evicted" and event.level == "warning"
    assert first is not None and event.detail["sha256"] == first.sha256
    outbox.close()
