"""People, robots, fields, runs, telemetry, interventions, events and the audit log."""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE users (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    role TEXT NOT NULL CHECK (role IN ('admin', 'agronomist', 'viewer')),
    password_hash TEXT NOT NULL,
    disabled INTEGER NOT NULL DEFAULT 0,
    created_utc TEXT NOT NULL
);
CREATE TABLE tokens (
    hash TEXT PRIMARY KEY,
    user_id INTEGER NOT NULL REFERENCES users(id),
    created_utc TEXT NOT NULL,
    expires_utc TEXT NOT NULL
);
CREATE TABLE robots (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    key_hash TEXT NOT NULL,
    disabled INTEGER NOT NULL DEFAULT 0,
    created_utc TEXT NOT NULL,
    last_seen_utc TEXT,
    mode TEXT,
    run_id TEXT,
    distance_along_row_m REAL,
    battery_pct REAL,
    estop INTEGER NOT NULL DEFAULT 0,
    model_version TEXT,
    target_model_version TEXT,
    model_healthy INTEGER NOT NULL DEFAULT 1,
    agent_version TEXT,
    outbox_depth INTEGER
);
CREATE TABLE fields (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    crop TEXT NOT NULL,
    row_spacing_m REAL NOT NULL,
    rows_geojson TEXT,
    created_utc TEXT NOT NULL
);
CREATE TABLE runs (
    id TEXT PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    field_id INTEGER NOT NULL REFERENCES fields(id),
    row TEXT NOT NULL,
    growth_stage TEXT NOT NULL,
    system TEXT NOT NULL,
    speed_mps REAL NOT NULL,
    model_version TEXT,
    started_utc TEXT NOT NULL,
    ended_utc TEXT,
    distance_m REAL NOT NULL DEFAULT 0,
    end_reason TEXT,
    started_by TEXT NOT NULL
);
CREATE INDEX runs_robot ON runs(robot_id, started_utc);
CREATE INDEX runs_field ON runs(field_id, started_utc);
CREATE TABLE telemetry (
    id INTEGER PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    seq INTEGER NOT NULL,
    time_utc TEXT NOT NULL,
    run_id TEXT,
    distance_along_row_m REAL,
    speed_mps REAL,
    heading_deg REAL,
    distance_ratio REAL,
    sigma_heading_deg REAL,
    sigma_ratio REAL,
    yaw_rate_dps REAL,
    safety TEXT
);
CREATE INDEX telemetry_robot_time ON telemetry(robot_id, time_utc);
CREATE TABLE interventions (
    id INTEGER PRIMARY KEY,
    run_id TEXT NOT NULL REFERENCES runs(id),
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    distance_along_row_m REAL NOT NULL,
    time_utc TEXT NOT NULL,
    cause TEXT NOT NULL,
    initiated_by TEXT NOT NULL,
    model_version TEXT,
    note TEXT NOT NULL DEFAULT ''
);
CREATE INDEX interventions_run ON interventions(run_id);
CREATE TABLE events (
    id INTEGER PRIMARY KEY,
    robot_id INTEGER REFERENCES robots(id),
    time_utc TEXT NOT NULL,
    level TEXT NOT NULL,
    name TEXT NOT NULL,
    detail TEXT NOT NULL DEFAULT '{}'
);
CREATE INDEX events_robot_time ON events(robot_id, time_utc);
CREATE TABLE audit (
    id INTEGER PRIMARY KEY,
    time_utc TEXT NOT NULL,
    actor TEXT NOT NULL,
    action TEXT NOT NULL,
    target TEXT NOT NULL DEFAULT '',
    detail TEXT NOT NULL DEFAULT '{}'
);
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
