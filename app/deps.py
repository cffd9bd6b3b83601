"""Shared request dependencies as ``Annotated`` aliases: the database, settings and who asks."""

from __future__ import annotations

import hmac
import json
import sqlite3
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import OAuth2PasswordBearer

from app.config import Settings
from app.db import Database, now_utc
from app.security import Role, keyed_hash, robot_id_of_key, role_rank

oauth2 = OAuth2PasswordBearer(tokenUrl="/api/v1/auth/token", auto_error=False)


@dataclass(frozen=True)
class Principal:
    """A person (with a role) or a robot (acting only as itself)."""

    kind: Literal["user", "robot"]
    id: int
    name: str
    role: Role | None = None  # people only

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.name}"


# Dependencies that do no I/O are ``async def``: FastAPI runs a plain ``def`` dependency in
# its thread pool, one hop per dependency, and on a loaded 2-core server each hop waits for a
# thread and the GIL (an e-stop POST went through five of them; docs/app.md, "Measured").


async def get_db(request: Request) -> Database:
    return request.app.state.db


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


Db = Annotated[Database, Depends(get_db)]
Config = Annotated[Settings, Depends(get_settings)]


def _unauthorised(detail: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, detail, headers={"WWW-Authenticate": "Bearer"}
    )


def authenticate(db: Database, settings: Settings, credential: str | None) -> Principal:
    """The principal a bearer credential (access token or robot key) stands for, or 401."""
    if not credential:
        raise _unauthorised("not authenticated: send 'Authorization: Bearer <token or robot key>'")
    with db.read() as conn:
        robot_id = robot_id_of_key(credential)
        if robot_id is not None:
            row = conn.execute(
                "SELECT id, name, key_hash, disabled FROM robots WHERE id = ?", (robot_id,)
            ).fetchone()
            if row is None or not hmac.compare_digest(
                row["key_hash"], keyed_hash(settings.secret, credential)
            ):
                raise _unauthorised("robot key not recognised")
            if row["disabled"]:
                raise _unauthorised(f"robot {row['name']} is disabled")
            return Principal("robot", row["id"], row["name"])
        row = conn.execute(
            "SELECT u.id, u.name, u.role, u.disabled, t.expires_utc FROM tokens t "
            "JOIN users u ON u.id = t.user_id WHERE t.hash = ?",
            (keyed_hash(settings.secret, credential),),
        ).fetchone()
    if row is None:
        raise _unauthorised("access token not recognised; log in again at /api/v1/auth/token")
    if row["expires_utc"] <= now_utc():
        raise _unauthorised("access token expired; log in again at /api/v1/auth/token")
    if row["disabled"]:
        raise _unauthorised(f"user {row['name']} is disabled")
    return Principal("user", row["id"], row["name"], row["role"])


def current_principal(
    db: Db, settings: Config, token: Annotated[str | None, Depends(oauth2)]
) -> Principal:
    return authenticate(db, settings, token)


def check_role(who: Principal, role: Role) -> Principal:
    """``who`` if a person with ``role`` or a higher one (robots: never), else 403."""
    if who.kind != "user" or role_rank(who.role or "viewer") < role_rank(role):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"this needs the {role} role or higher; {who.label} "
            f"{'is a robot' if who.kind == 'robot' else f'has {who.role}'}",
        )
    return who


def require(role: Role):  # type: ignore[no-untyped-def]
    """A dependency that admits people with ``role`` or a higher one (robots: never)."""

    async def check(who: Annotated[Principal, Depends(current_principal)]) -> Principal:
        return check_role(who, role)

    return check


def robot_only(who: Principal) -> Principal:
    """``who`` if a robot, else 403."""
    if who.kind != "robot":
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this endpoint takes a robot key")
    return who


async def _robot(who: Annotated[Principal, Depends(current_principal)]) -> Principal:
    return robot_only(who)


async def _anyone(who: Annotated[Principal, Depends(current_principal)]) -> Principal:
    return who


Viewer = Annotated[Principal, Depends(require("viewer"))]
Agronomist = Annotated[Principal, Depends(require("agronomist"))]
Admin = Annotated[Principal, Depends(require("admin"))]
Robot = Annotated[Principal, Depends(_robot)]
Anyone = Annotated[Principal, Depends(_anyone)]


def audit(
    conn: sqlite3.Connection, who: Principal | str, action: str, target: str = "", **detail: Any
) -> None:
    """Record who did what, in the caller's transaction (so it is stored only if the act is)."""
    conn.execute(
        "INSERT INTO audit (time_utc, actor, action, target, detail) VALUES (?, ?, ?, ?, ?)",
        (
            now_utc(),
            who.label if isinstance(who, Principal) else who,
            action,
            target,
            json.dumps(detail, default=str),
        ),
    )


def not_found(what: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"{what} not found")
