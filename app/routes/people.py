"""Log in (OAuth2 password flow), who am I, and user management (admins)."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi.security import OAuth2PasswordRequestForm
from pydantic import BaseModel, ConfigDict, Field

from app.db import iso_utc, now_utc
from app.deps import Admin, Config, Db, Viewer, audit, not_found
from app.pagination import Paging, page
from app.security import (
    MIN_PASSWORD_CHARS,
    hash_password,
    keyed_hash,
    new_token,
    verify_password,
)

router = APIRouter(tags=["people"])
Role = Literal["admin", "agronomist", "viewer"]
USER_COLUMNS = "id, name, role, disabled, created_utc"


class Token(BaseModel):
    access_token: str
    token_type: str = "bearer"
    expires_utc: str
    role: str


class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.@-]+$")
    role: Role
    password: str = Field(min_length=MIN_PASSWORD_CHARS, max_length=1000)


class UserUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Role | None = None
    disabled: bool | None = None
    password: str | None = Field(default=None, min_length=MIN_PASSWORD_CHARS, max_length=1000)


class UserPublic(BaseModel):
    id: int
    name: str
    role: str
    disabled: bool
    created_utc: str


def create_user(conn: sqlite3.Connection, name: str, role: str, password: str) -> dict[str, Any]:
    """Insert a user; ValueError when the name is taken (the CLI and the API both call it)."""
    if conn.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone():
        raise ValueError(f"a user named {name!r} already exists")
    cur = conn.execute(
        "INSERT INTO users (name, role, password_hash, created_utc) VALUES (?, ?, ?, ?)",
        (name, role, hash_password(password), now_utc()),
    )
    return dict(
        conn.execute(f"SELECT {USER_COLUMNS} FROM users WHERE id = ?", (cur.lastrowid,)).fetchone()
    )


@router.post("/auth/token")
def login(form: Annotated[OAuth2PasswordRequestForm, Depends()], db: Db, settings: Config) -> Token:
    """Exchange a user name and password for a bearer token (OAuth2 password flow)."""
    with db.read() as conn:
        row = conn.execute(
            "SELECT id, password_hash, role, disabled FROM users WHERE name = ?", (form.username,)
        ).fetchone()
    if row is None or row["disabled"] or not verify_password(row["password_hash"], form.password):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "wrong user name or password",
            headers={"WWW-Authenticate": "Bearer"},
        )
    token = new_token()
    expires = iso_utc(datetime.now(UTC) + timedelta(seconds=settings.token_ttl_s))
    with db.write() as conn:
        conn.execute("DELETE FROM tokens WHERE expires_utc <= ?", (now_utc(),))
        conn.execute(
            "INSERT INTO tokens (hash, user_id, created_utc, expires_utc) VALUES (?, ?, ?, ?)",
            (keyed_hash(settings.secret, token), row["id"], now_utc(), expires),
        )
    return Token(access_token=token, expires_utc=expires, role=row["role"])


@router.get("/me")
def me(who: Viewer) -> dict[str, Any]:
    return {"id": who.id, "name": who.name, "role": who.role}


@router.get("/users")
def list_users(db: Db, who: Admin, paging: Paging) -> dict[str, Any]:
    with db.read() as conn:
        return page(conn, "users", [], [], "id", paging, USER_COLUMNS)


@router.post("/users", status_code=201)
def add_user(body: UserCreate, db: Db, who: Admin) -> UserPublic:
    with db.write() as conn:
        try:
            user = create_user(conn, body.name, body.role, body.password)
        except ValueError as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
        audit(conn, who, "user.create", f"user:{body.name}", role=body.role)
    return UserPublic(**user)


@router.patch("/users/{user_id}")
def update_user(user_id: int, body: UserUpdate, db: Db, who: Admin) -> UserPublic:
    with db.write() as conn:
        row = conn.execute("SELECT * FROM users WHERE id = ?", (user_id,)).fetchone()
        if row is None:
            raise not_found(f"user {user_id}")
        if user_id == who.id and (body.disabled or (body.role and body.role != "admin")):
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                "an admin cannot disable or demote themself; ask another admin",
            )
        if body.role is not None:
            conn.execute("UPDATE users SET role = ? WHERE id = ?", (body.role, user_id))
        if body.disabled is not None:
            conn.execute("UPDATE users SET disabled = ? WHERE id = ?", (body.disabled, user_id))
            if body.disabled:
                conn.execute("DELETE FROM tokens WHERE user_id = ?", (user_id,))
        if body.password is not None:
            conn.execute(
                "UPDATE users SET password_hash = ? WHERE id = ?",
                (hash_password(body.password), user_id),
            )
            conn.execute("DELETE FROM tokens WHERE user_id = ?", (user_id,))
        audit(
            conn,
            who,
            "user.update",
            f"user:{row['name']}",
            **body.model_dump(exclude_none=True, exclude={"password"}),
            password_changed=body.password is not None,
        )
        user = conn.execute(f"SELECT {USER_COLUMNS} FROM users WHERE id = ?", (user_id,)).fetchone()
    return UserPublic(**dict(user))
