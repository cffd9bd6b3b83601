"""Log in (OAuth2 password flow), who am I, and user management (admins)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi.security import OAuth2PasswordRequestForm

from app.db import iso_utc, now_utc
from app.deps import Admin, Config, Db, Viewer, audit, not_found
from app.pagination import Page, Paging, page
from app.schemas.people import Me, Token, UserCreate, UserPublic, UserUpdate
from app.security import hash_password, keyed_hash, new_token, verify_password
from app.services.people import USER_COLUMNS, create_user, user_row

router = APIRouter(tags=["people"])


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
def me(who: Viewer) -> Me:
    return Me(id=who.id, name=who.name, role=who.role)


@router.get("/users")
def list_users(db: Db, who: Admin, paging: Paging) -> Page[UserPublic]:
    with db.read() as conn:
        return page(conn, "users", [], [], "id", paging, UserPublic, USER_COLUMNS)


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
        user = user_row(conn, user_id)
    return UserPublic(**user)
