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
    names = _names()
    assert pending_migrations(db) == names[names.index("m0003_models") :]


def _apply_one(path: Path, sql: str) -> None:
    """``sql`` as one migration of its own set, applied as the server applies its own."""
    import sqlite_utils
    from sqlite_utils.migrations import Migrations

    from app.db import connect
    from migrations._sql import run_statements

    m = Migrations("sql-test")
    m(name="m0001")(lambda db: run_statements(db, sql))
    db = sqlite_utils.Database(connect(path))
    try:
        m.apply(db)
    finally:
        db.conn.close()


def test_semicolons_in_literals_and_trigger_bodies_stay_in_their_statement(tmp_path: Path) -> None:
    db = tmp_path / "sql.db"
    _apply_one(
        db,
        """
        CREATE TABLE notes (id INTEGER PRIMARY KEY, text TEXT NOT NULL DEFAULT 'a;b');
        CREATE TABLE log (what TEXT);  -- a comment; with a semicolon
        CREATE TRIGGER notes_logged AFTER INSERT ON notes BEGIN
            INSERT INTO log (what) VALUES ('note; ' || NEW.text);
            UPDATE notes SET text = text || ';' WHERE id = NEW.id;
        END;
        INSERT INTO notes (id) VALUES (1);
        """,
    )
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT text FROM notes").fetchall() == [("a;b;",)]
    assert conn.execute("SELECT what FROM log").fetchall() == [("note; a;b",)]


def test_a_failing_statement_rolls_back_the_statements_before_it(tmp_path: Path) -> None:
    db = tmp_path / "sql.db"
    try:
        _apply_one(db, "CREATE TABLE kept (x TEXT DEFAULT ';'); INSERT INTO missing VALUES (1);")
    except sqlite3.OperationalError as exc:
        assert "missing" in str(exc)
    else:
        raise AssertionError("the insert into a missing table should fail")
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT name FROM sqlite_master WHERE name = 'kept'").fetchone() is None


def test_an_unfinished_statement_is_refused_before_anything_runs(tmp_path: Path) -> None:
    import pytest

    from migrations._sql import statements

    with pytest.raises(ValueError, match="ends inside a statement"):
        list(statements("CREATE TABLE a (x); CREATE TRIGGER t AFTER INSERT ON a BEGIN SELECT 1;"))
    assert list(statements("SELECT 1; SELECT 2")) == ["SELECT 1;", "SELECT 2"]


def _columns(db: Path, table: str) -> set[str]:
    conn = sqlite3.connect(db)
    try:
        return {row[1] for row in conn.execute(f"PRAGMA table_info({table})")}
    finally:
        conn.close()


def test_every_wire_field_has_its_column(tmp_path: Path) -> None:
    """A field added to a wire body needs a migration adding its column (ingest stores every
    field of TelemetryBody in ``telemetry`` and of StatusBody in ``robots``)."""
    from app.services.ingest import STATUS_COLUMNS, TELEMETRY_COLUMNS, wire_fields
    from cropfollow.messages import StatusBody, TelemetryBody

    db = tmp_path / "fresh.db"
    migrate(db)
    assert set(TELEMETRY_COLUMNS) == set(wire_fields(TelemetryBody)) and TELEMETRY_COLUMNS
    missing = set(TELEMETRY_COLUMNS) - _columns(db, "telemetry")
    assert not missing, f"telemetry lacks columns for TelemetryBody's {sorted(missing)}"
    missing = set(STATUS_COLUMNS) - _columns(db, "robots")
    assert not missing, f"robots lacks columns for StatusBody's {sorted(missing)}"
    assert set(STATUS_COLUMNS) == set(wire_fields(StatusBody)) and "mode" in STATUS_COLUMNS
