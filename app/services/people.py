"""People: accounts with a role, created by the API and by `cropfollow server add-user`."""

from __future__ import annotations

import sqlite3
from typing import Any

from app.db import now_utc
from app.security import Role, hash_password
from app.services.passwords import check_password

USER_COLUMNS = "id, name, role, disabled, created_utc"  # never the password hash


class UserExistsError(ValueError):
    """A name taken already (names are case-insensitive: "Ann" is "ann")."""


def new_password_hash(password: str, name: str) -> str:
    """The stored form of ``name``'s new password; WeakPasswordError if it is refused.
    Routes call it before taking the writer lock: a hash is ~0.3 s that no write waits for."""
    check_password(password, name)
    return hash_password(password)


def create_user(
    conn: sqlite3.Connection,
    name: str,
    role: Role,
    password: str | None = None,
    *,
    password_hash: str | None = None,
) -> dict[str, Any]:
    """Insert a user with ``password`` (or its ``new_password_hash``); UserExistsError when
    the name is taken in any case, WeakPasswordError when the password is refused (the CLI
    and the API both call it)."""
    taken = conn.execute("SELECT name FROM users WHERE name = ? COLLATE NOCASE", (name,)).fetchone()
    if taken:
        raise UserExistsError(
            f"a user named {taken['name']!r} already exists (user names are case-insensitive)"
        )
    if password_hash is None:
        if password is None:
            raise TypeError("create_user needs a password or a password_hash")
        password_hash = new_password_hash(password, name)
    cur = conn.execute(
        "INSERT INTO users (name, role, password_hash, created_utc) VALUES (?, ?, ?, ?)",
        (name, role, password_hash, now_utc()),
    )
    return user_row(conn, int(cur.lastrowid or 0))


def set_password_hash(conn: sqlite3.Connection, user_id: int, password_hash: str) -> None:
    """A new password (from ``new_password_hash``); the user's tokens are revoked."""
    conn.execute("UPDATE users SET password_hash = ? WHERE id = ?", (password_hash, user_id))
    conn.execute("DELETE FROM tokens WHERE user_id = ?", (user_id,))


def find_login(conn: sqlite3.Connection, name: str) -> sqlite3.Row | None:
    """The user a login names, in any case."""
    return conn.execute(
        "SELECT id, name, password_hash, role, disabled FROM users WHERE name = ? COLLATE NOCASE",
        (name,),
    ).fetchone()


def user_row(conn: sqlite3.Connection, user_id: int) -> dict[str, Any]:
    return dict(
        conn.execute(f"SELECT {USER_COLUMNS} FROM users WHERE id = ?", (user_id,)).fetchone()
    )
