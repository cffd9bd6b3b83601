"""Migrations: a fresh database gets every one; a database of the first one is upgraded."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from app.db import migrate, pending_migrations
from migrations import MODULES


def _names() -> list[str]:
    return [m.__name__.rsplit(".", 1)[-1] for m in MODULES]


def test_fresh_database_gets_every_migration(tmp_path: Path) -> None:
    db = tmp_path / "fresh.db"
    assert migrate(db) == _names()
    assert pending_migrations(db) == []
    assert migrate(db) == []  # idempotent
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"users", "robots", "runs", "received", "commands", "models", "rollouts"} <= tables


def test_a_database_made_by_the_first_migration_is_upgraded_with_its_rows(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    first, *rest = _names()
    assert migrate(db, stop_before=rest[0]) == [first]
    conn = sqlite3.connect(db)
    conn.execute(
        "INSERT INTO robots (name, key_hash, created_utc, mode) VALUES ('old', 'h', 't', 'idle')"
    )
    conn.commit()
    conn.close()
    assert pending_migrations(db) == rest
    assert migrate(db) == rest
    conn = sqlite3.connect(db)
    row = conn.execute("SELECT name, mode, stored_seq, status_seq FROM robots").fetchone()
    assert row == ("old", "idle", 0, 0)


def test_a_failing_migration_leaves_nothing_behind(tmp_path: Path, monkeypatch) -> None:
    import migrations.m0003_models as m3

    db = tmp_path / "half.db"
    migrate(db, stop_before="m0003_models")

    def broken(database) -> None:  # type: ignore[no-untyped-def]
        database.execute("CREATE TABLE models (version TEXT)")
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(m3, "apply", broken)
    try:
        migrate(db)
    except RuntimeError:
        pass
    else:
        raise AssertionError("the broken migration should raise")
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT name FROM sqlite_master WHERE name = 'models'").fetchone() is None
    monkeypatch.undo()
    assert pending_migrations(db) == ["m0003_models"]
