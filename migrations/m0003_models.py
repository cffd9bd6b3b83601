"""Model registry (immutable versions, movable aliases with history) and staged rollouts."""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE models (
    version TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    bytes INTEGER NOT NULL,
    file TEXT NOT NULL,
    manifest TEXT NOT NULL,
    uploaded_by TEXT NOT NULL,
    uploaded_utc TEXT NOT NULL
);
CREATE TABLE aliases (
    alias TEXT PRIMARY KEY,
    version TEXT NOT NULL REFERENCES models(version),
    moved_utc TEXT NOT NULL
);
CREATE TABLE alias_history (
    id INTEGER PRIMARY KEY,
    alias TEXT NOT NULL,
    version TEXT NOT NULL,
    previous TEXT,
    moved_by TEXT NOT NULL,
    moved_utc TEXT NOT NULL
);
CREATE TABLE rollouts (
    id INTEGER PRIMARY KEY,
    version TEXT NOT NULL REFERENCES models(version),
    state TEXT NOT NULL,
    stage INTEGER NOT NULL DEFAULT 0,
    stages INTEGER NOT NULL,
    max_failures INTEGER NOT NULL,
    detail TEXT NOT NULL DEFAULT '',
    created_by TEXT NOT NULL,
    created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL
);
CREATE TABLE rollout_robots (
    rollout_id INTEGER NOT NULL REFERENCES rollouts(id),
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    stage INTEGER NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending',
    previous_version TEXT,
    command_id TEXT,
    detail TEXT NOT NULL DEFAULT '',
    updated_utc TEXT NOT NULL,
    PRIMARY KEY (rollout_id, robot_id)
);
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
