"""The store's pointer and the journal: written whole, refused or set aside when damaged."""

from __future__ import annotations

import hashlib
import json

import pytest

from robot_agent.updater.journal import Deploy, Journal, Record
from robot_agent.updater.store import ModelRef, Store, StoreError


def test_the_pointer_moves_only_to_a_version_stored_intact(tmp_path) -> None:
    store = Store(tmp_path)
    src = tmp_path / "p.cfpkg"
    src.write_bytes(b"package bytes")
    ref = ModelRef("v1", hashlib.sha256(b"package bytes").hexdigest())
    store.stage(ref, src, b"{}")
    store.set_current(ref, None)
    assert store.pointer().current == ref and store.holds(ref)
    wrong = ModelRef("v1", "0" * 64)
    with pytest.raises(StoreError, match="not stored intact"):
        store.set_current(wrong, ref)
    with pytest.raises(StoreError, match="does not hash"):
        store.stage(ModelRef("v2", "1" * 64), src, b"{}")  # the copy is checked too
    assert store.pointer().current == ref
    assert store.versions() == ["v1"]  # nothing half-stored


def test_temporary_files_a_kill_left_are_removed_and_a_damaged_pointer_is_refused(tmp_path):
    store = Store(tmp_path)
    (tmp_path / "models" / ".tmp-abc").write_bytes(b"half a pointer")
    Store(tmp_path)
    assert not (tmp_path / "models" / ".tmp-abc").exists()
    (tmp_path / "models" / "current").write_text('{"current": {"version": "v1"')
    with pytest.raises(StoreError, match="is not a model pointer"):
        store.pointer()


def test_the_journal_round_trips_and_an_unreadable_one_is_set_aside(tmp_path) -> None:
    journal = Journal(tmp_path)
    d = Deploy("v2", "a" * 64, 10, "/api/v1/models/v2/download", 3, 4, rollback=True)
    rec = Record(deploy=d, state="downloading", bytes_done=5, etag='"e"', max_generation=4)
    journal.save(rec)
    assert Journal(tmp_path).load() == rec
    (tmp_path / "journal.json").write_text("{not json")
    again = Journal(tmp_path)
    assert again.load() == Record() and "unreadable" in again.recovered_from
    assert (tmp_path / "journal.json.unreadable").read_text() == "{not json"
    bad = {**rec.to_dict(), "state": "installed"}
    (tmp_path / "journal.json").write_text(json.dumps(bad))
    assert Journal(tmp_path).load() == Record()


def test_a_deploy_with_a_bad_field_says_which() -> None:
    with pytest.raises(ValueError, match="64 lower-case hex"):
        Deploy("v2", "xyz", 10, "/api/v1/models/v2/download")
    with pytest.raises(ValueError, match="must be a path on the server"):
        Deploy("v2", "a" * 64, 10, "http://elsewhere/v2")
    with pytest.raises(ValueError, match="is not allowed"):
        Deploy("../etc", "a" * 64, 10, "/x")
