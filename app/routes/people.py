"""Log in (OAuth2 password flow) and out, who am I, and user management (admins)."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.security import OAuth2PasswordRequestForm

from app.db import Database, iso_utc, now_utc
from app.deps import Admin, Config, Db, Viewer, audit, not_found, oauth2
from app.pagination import Page, Paging, page
from app.schemas.people import Me, Token, UserCreate, UserPublic, UserUpdate
from app.security import keyed_hash, new_token
from app.services.logins import LoginRefusedError, Logins
from app.services.passwords import WeakPasswordError
from app.services.people import (
    USER_COLUMNS,
    UserExistsError,
    create_user,
    find_login,
    new_password_hash,
    set_password_hash,
    user_row,
)

router = APIRouter(tags=["people"])
AUDIT_NAME_CHARS = 100  # a login's user name as typed is kept in the audit log up to this


def _too_many(exc: LoginRefusedError) -> HTTPException:
    return HTTPException(
        status.HTTP_429_TOO_MANY_REQUESTS, str(exc), headers={"Retry-After": str(exc.retry_after_s)}
    )


def _wrong() -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED,
        "wrong user name or password",
        headers={"WWW-Authenticate": "Bearer"},
    )


def _find(db: Database, name: str):  # type: ignore[no-untyped-def]
    with db.read() as conn:
        return find_login(conn, name)


def _record_failure(db: Database, name: str, address: str, locked: bool, max_in_a_row: int) -> None:
    with db.write() as conn:  # the password itself is never recorded
        target = f"user:{name[:AUDIT_NAME_CHARS]}"
        audit(conn, f"address:{address}", "auth.failure", target)
        if locked:
            audit(conn, f"address:{address}", "auth.lockout", target, failures=max_in_a_row)


@router.post(
    "/auth/token",
    responses={429: {"description": "too many failed logins, or the server is busy checking "
                     "passwords; `Retry-After` says when to try again"}},
)  # fmt: skip
async def login(
    request: Request,
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    db: Db,
    settings: Config,
) -> Token:
    """Exchange a user name (any case) and password for a bearer token (OAuth2 password flow).

    The password is hashed on threads of its own, never in the pool that e-stops and
    batches use; when they are busy, or after repeated failures, the answer is 429."""
    logins: Logins = request.app.state.logins
    address = request.client.host if request.client else "unknown"
    name = form.username
    try:
        logins.throttle.check(name, address)
    except LoginRefusedError as exc:
        # Held before the answer: the admission slot it holds keeps a flood to a few a second.
        await asyncio.sleep(min(settings.login_refused_hold_s, exc.retry_after_s))
        raise _too_many(exc) from None
    try:
        row = await run_in_threadpool(_find, db, name)  # a short read; no hash in this pool
        ok = await logins.gate.check(row["password_hash"] if row else None, form.password)
    except LoginRefusedError as exc:
        raise _too_many(exc) from None
    if not ok or row is None or row["disabled"]:
        locked = logins.throttle.failed(name, address) if not ok else False
        await run_in_threadpool(
            _record_failure, db, name, address, locked, settings.login_max_failures
        )
        raise _wrong()
    logins.throttle.succeeded(name, address)
    token = new_token()
    expires = iso_utc(datetime.now(UTC) + timedelta(seconds=settings.token_ttl_s))

    def store() -> None:
        with db.write() as conn:
            conn.execute("DELETE FROM tokens WHERE expires_utc <= ?", (now_utc(),))
            conn.execute(
                "INSERT INTO tokens (hash, user_id, created_utc, expires_utc) VALUES (?, ?, ?, ?)",
                (keyed_hash(settings.secret, token), row["id"], now_utc(), expires),
            )

    await run_in_threadpool(store)
    return Token(access_token=token, expires_utc=expires, role=row["role"])


@router.post("/auth/logout", status_code=204)
def logout(
    who: Viewer, db: Db, settings: Config, token: Annotated[str | None, Depends(oauth2)]
) -> Response:
    """Revoke the access token this request presents (other sessions stay logged in)."""
    with db.write() as conn:
        conn.execute(
            "DELETE FROM tokens WHERE hash = ?", (keyed_hash(settings.secret, token or ""),)
        )
    return Response(status_code=204)


@router.get("/me")
def me(who: Viewer) -> Me:
    return Me(id=who.id, name=who.name, role=who.role)


@router.get("/users")
def list_users(db: Db, who: Admin, paging: Paging) -> Page[UserPublic]:
    with db.read() as conn:
        return page(conn, "users", [], [], "id", paging, UserPublic, USER_COLUMNS)


def _refused(exc: WeakPasswordError) -> HTTPException:
    return HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY, str(exc))


@router.post("/users", status_code=201)
def add_user(body: UserCreate, db: Db, who: Admin) -> UserPublic:
    try:
        hashed = new_password_hash(body.password, body.name)  # before the writer lock
    except WeakPasswordError as exc:
        raise _refused(exc) from exc
    with db.write() as conn:
        try:
            user = create_user(conn, body.name, body.role, password_hash=hashed)
        except UserExistsError as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
        audit(conn, who, "user.create", f"user:{body.name}", role=body.role)
    return UserPublic(**user)


@router.patch("/users/{user_id}")
def update_user(user_id: int, body: UserUpdate, db: Db, who: Admin) -> UserPublic:
    hashed = None
    if body.password is not None:
        with db.read() as conn:
            named = conn.execute("SELECT name FROM users WHERE id = ?", (user_id,)).fetchone()
        if named is None:
            raise not_found(f"user {user_id}")
        try:
            hashed = new_password_hash(body.password, named["name"])  # before the writer lock
        except WeakPasswordError as exc:
            raise _refused(exc) from exc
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
        if hashed is not None:
            set_password_hash(conn, user_id, hashed)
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
