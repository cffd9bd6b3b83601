"""Robots: registration with a key shown once, the stored row, and liveness from last contact."""

from __future__ import annotations

import hmac
import sqlite3
from datetime import UTC, datetime
from typing import Any

from app.config import Settings
from app.db import now_utc
from app.schemas.robots import Liveness
from app.security import keyed_hash, new_robot_key
from app.services.links import CLOSE_FORBIDDEN, CLOSE_UNAUTHORISED, Closing

ROBOT_COLUMNS = (
    "id, name, disabled, created_utc, last_seen_utc, mode, run_id, distance_along_row_m, "
    "battery_pct, estop, model_version, target_model_version, model_healthy, agent_version, "
    "outbox_depth, stored_seq"
)  # never the key hash


class RobotNotFoundError(LookupError):
    """No robot has this id."""


def create_robot(conn: sqlite3.Connection, name: str, secret: str) -> tuple[dict[str, Any], str]:
    """Insert a robot and make its key; ValueError when the name is taken."""
    if conn.execute("SELECT 1 FROM robots WHERE name = ?", (name,)).fetchone():
        raise ValueError(f"a robot named {name!r} already exists")
    cur = conn.execute(
        "INSERT INTO robots (name, key_hash, created_utc) VALUES (?, '', ?)", (name, now_utc())
    )
    rid = int(cur.lastrowid or 0)
    key = new_robot_key(rid)
    conn.execute("UPDATE robots SET key_hash = ? WHERE id = ?", (keyed_hash(secret, key), rid))
    return dict(robot_row(conn, rid)), key


def robot_row(conn: sqlite3.Connection, robot_id: int) -> sqlite3.Row:
    """The robot's stored row; RobotNotFoundError when there is none."""
    row = conn.execute(f"SELECT {ROBOT_COLUMNS} FROM robots WHERE id = ?", (robot_id,)).fetchone()
    if row is None:
        raise RobotNotFoundError(f"robot {robot_id}")
    return row


def revoked(conn: sqlite3.Connection, robot_id: int, key_hash: str) -> Closing | None:
    """Why the key with this keyed hash no longer speaks for the robot (a new key was issued,
    the robot was disabled or removed), as the close its link gets; None while it does.
    Read in the caller's transaction, so a batch checked here is stored only if the key
    still held when it was."""
    row = conn.execute(
        "SELECT name, key_hash, disabled FROM robots WHERE id = ?", (robot_id,)
    ).fetchone()
    if row is None or not hmac.compare_digest(row["key_hash"], key_hash):
        return Closing(CLOSE_UNAUTHORISED, "this robot's key was replaced: use its new key")
    if row["disabled"]:
        return Closing(CLOSE_FORBIDDEN, f"robot {row['name']} is disabled")
    return None


def liveness(last_seen_utc: str | None, settings: Settings, connected: bool) -> Liveness:
    """online / stale / offline from when the robot was last heard (or its live link)."""
    if connected:
        return "online"
    if not last_seen_utc:
        return "offline"
    age_s = (datetime.now(UTC) - datetime.fromisoformat(last_seen_utc)).total_seconds()
    if age_s <= settings.stale_after_s:
        return "online"
    return "stale" if age_s <= settings.offline_after_s else "offline"


def describe(
    row: sqlite3.Row | dict[str, Any], settings: Settings, connected: bool
) -> dict[str, Any]:
    """The stored row as the API shows it: booleans as booleans, and the robot's link."""
    d = dict(row)
    for flag in ("estop", "model_healthy", "disabled"):
        d[flag] = bool(d[flag])
    d["link"] = liveness(d["last_seen_utc"], settings, connected)
    return d
