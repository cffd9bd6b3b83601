"""People: accounts with a role, created by the API and by `cropfollow server add-user`."""

from __future__ import annotations

import sqlite3
from typing import Any

from app.db import now_utc
from app.security import Role, hash_password

USER_COLUMNS = "id, name, role, disabled, created_utc"  # never the password hash


def create_user(conn: sqlite3.Connection, name: str, role: Role, password: str) -> dict[str, Any]:
    """Insert a user; ValueError when the name is taken (the CLI and the API both call it)."""
    if conn.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone():
        raise ValueError(f"a user named {name!r} already exists")
    cur = conn.execute(
        "INSERT INTO users (name, role, password_hash, created_utc) VALUES (?, ?, ?, ?)",
        (name, role, hash_password(password), now_utc()),
    )
    return user_row(conn, int(cur.lastrowid or 0))


def user_row(conn: sqlite3.Connection, user_id: int) -> dict[str, Any]:
    return dict(
        conn.execute(f"SELECT {USER_COLUMNS} FROM users WHERE id = ?", (user_id,)).fetchone()
    )
