"""The robot link: the sequence numbers already stored (dedupe) and commands down."""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE received (
    robot_id INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    PRIMARY KEY (robot_id, seq)
) WITHOUT ROWID;
CREATE TABLE commands (
    id TEXT PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    name TEXT NOT NULL,
    args TEXT NOT NULL DEFAULT '{}',
    state TEXT NOT NULL DEFAULT 'queued',
    detail TEXT NOT NULL DEFAULT '',
    issued_by TEXT NOT NULL,
    created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL
);
CREATE INDEX commands_robot_state ON commands(robot_id, state);
ALTER TABLE robots ADD COLUMN stored_seq INTEGER NOT NULL DEFAULT 0;
ALTER TABLE robots ADD COLUMN status_seq INTEGER NOT NULL DEFAULT 0;
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
