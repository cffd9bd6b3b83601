"""Robots: register (key shown once), status with online/stale/offline, telemetry, commands."""

from __future__ import annotations

import sqlite3
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field

from app.config import Settings
from app.db import iso_param, now_utc
from app.deps import Admin, Agronomist, Config, Db, Principal, Viewer, audit, not_found
from app.pagination import Paging, filters, page
from app.security import keyed_hash, new_robot_key
from app.services import commands, rollouts

router = APIRouter(tags=["robots"])
ROBOT_COLUMNS = (
    "id, name, disabled, created_utc, last_seen_utc, mode, run_id, distance_along_row_m, "
    "battery_pct, estop, model_version, target_model_version, model_healthy, agent_version, "
    "outbox_depth, stored_seq"
)
OPERATOR_COMMANDS = ("pause", "resume", "stop", "estop", "reset_estop")


class RobotCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")


class RobotUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    disabled: bool


class CommandCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: Literal["pause", "resume", "stop", "estop", "reset_estop", "deploy_model"]
    version: str | None = Field(default=None, description="deploy_model only: the model version")


def liveness(row: dict[str, Any], settings: Settings, connected: bool) -> str:
    """online / stale / offline from when the robot was last heard (or its live link)."""
    if connected:
        return "online"
    if not row.get("last_seen_utc"):
        return "offline"
    age_s = (datetime.now(UTC) - datetime.fromisoformat(row["last_seen_utc"])).total_seconds()
    if age_s <= settings.stale_after_s:
        return "online"
    return "stale" if age_s <= settings.offline_after_s else "offline"


def describe(row: sqlite3.Row | dict[str, Any], request: Request) -> dict[str, Any]:
    d = dict(row)
    d["estop"] = bool(d["estop"])
    d["model_healthy"] = bool(d["model_healthy"])
    d["disabled"] = bool(d["disabled"])
    d["link"] = liveness(d, request.app.state.settings, request.app.state.links.connected(d["id"]))
    return d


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
    return dict(
        conn.execute(f"SELECT {ROBOT_COLUMNS} FROM robots WHERE id = ?", (rid,)).fetchone()
    ), key


def robot_row(conn: sqlite3.Connection, robot_id: int) -> sqlite3.Row:
    row = conn.execute(f"SELECT {ROBOT_COLUMNS} FROM robots WHERE id = ?", (robot_id,)).fetchone()
    if row is None:
        raise not_found(f"robot {robot_id}")
    return row


def send(request: Request, robot_id: int, *published: tuple[str, dict[str, Any]]) -> None:
    """After a commit: wake the robot's link and tell the tablets."""
    request.app.state.links.wake(robot_id)
    for topic, data in published:
        request.app.state.broker.publish(topic, data)


@router.get("/robots")
def list_robots(
    request: Request,
    db: Db,
    who: Viewer,
    paging: Paging,
    link: Annotated[Literal["online", "stale", "offline"] | None, Query()] = None,
) -> dict[str, Any]:
    """Every robot with its last status; ``link`` is derived from when it was last heard
    (so the filter runs here, before the page is cut: a fleet is tens of robots, not millions)."""
    with db.read() as conn:
        rows = conn.execute(f"SELECT {ROBOT_COLUMNS} FROM robots ORDER BY id").fetchall()
    items = [describe(r, request) for r in rows]
    if link is not None:
        items = [r for r in items if r["link"] == link]
    return {
        "items": items[paging.offset : paging.offset + paging.limit],
        "total": len(items),
        "limit": paging.limit,
        "offset": paging.offset,
    }


@router.post("/robots", status_code=201)
def add_robot(
    body: RobotCreate, db: Db, who: Admin, settings: Config, request: Request
) -> dict[str, Any]:
    """Register a robot. Its key is in this answer only: put it on the robot now."""
    with db.write() as conn:
        try:
            row, key = create_robot(conn, body.name, settings.secret)
        except ValueError as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
        audit(conn, who, "robot.create", f"robot:{body.name}")
    return {**describe(row, request), "key": key}


@router.get("/robots/{robot_id}")
def get_robot(robot_id: int, request: Request, db: Db, who: Viewer) -> dict[str, Any]:
    with db.read() as conn:
        return describe(robot_row(conn, robot_id), request)


@router.patch("/robots/{robot_id}")
def update_robot(
    robot_id: int, body: RobotUpdate, request: Request, db: Db, who: Admin
) -> dict[str, Any]:
    with db.write() as conn:
        row = robot_row(conn, robot_id)
        conn.execute("UPDATE robots SET disabled = ? WHERE id = ?", (body.disabled, robot_id))
        audit(conn, who, "robot.update", f"robot:{row['name']}", disabled=body.disabled)
        return describe(robot_row(conn, robot_id), request)


@router.post("/robots/{robot_id}/key")
def rotate_key(robot_id: int, db: Db, who: Admin, settings: Config) -> dict[str, Any]:
    """A new key for the robot; the old one stops working at once."""
    with db.write() as conn:
        row = robot_row(conn, robot_id)
        key = new_robot_key(robot_id)
        conn.execute(
            "UPDATE robots SET key_hash = ? WHERE id = ?",
            (keyed_hash(settings.secret, key), robot_id),
        )
        audit(conn, who, "robot.rotate_key", f"robot:{row['name']}")
    return {"id": robot_id, "name": row["name"], "key": key}


@router.get("/robots/{robot_id}/telemetry")
def telemetry(
    robot_id: int,
    db: Db,
    who: Viewer,
    paging: Paging,
    run_id: str | None = None,
    since: Annotated[datetime | None, Query(description="ISO time, inclusive")] = None,
    until: Annotated[datetime | None, Query(description="ISO time, exclusive")] = None,
) -> dict[str, Any]:
    with db.read() as conn:
        robot_row(conn, robot_id)
        where, args = filters(
            ("robot_id = ?", robot_id),
            ("run_id = ?", run_id),
            ("time_utc >= ?", iso_param(since)),
            ("time_utc < ?", iso_param(until)),
        )
        return page(conn, "telemetry", where, args, "time_utc DESC, seq DESC", paging)


def issue_command(
    request: Request, db: Db, who: Principal, robot_id: int, name: str, args: dict[str, Any]
) -> dict[str, Any]:
    with db.write() as conn:
        row = robot_row(conn, robot_id)
        cmd = commands.issue(conn, robot_id, name, args, who.label)
        audit(conn, who, f"command.{name}", f"robot:{row['name']}", command_id=cmd["id"], **args)
    send(request, robot_id, ("commands", cmd))
    return cmd


@router.post("/robots/{robot_id}/commands", status_code=201)
def command(
    robot_id: int, body: CommandCreate, request: Request, db: Db, who: Agronomist
) -> dict[str, Any]:
    """pause, resume, stop, estop, reset_estop (agronomists); deploy_model (admins).

    Start a run with POST /robots/{robot_id}/runs, which records the run."""
    args: dict[str, Any] = {}
    if body.name == "deploy_model":
        if who.role != "admin":
            raise HTTPException(status.HTTP_403_FORBIDDEN, "deploy_model needs the admin role")
        if not body.version:
            raise HTTPException(422, "deploy_model needs a version")
        with db.read() as conn:
            try:
                args = rollouts.deploy_args(conn, body.version, None)
            except rollouts.RolloutError as exc:
                raise HTTPException(404, str(exc)) from exc
    elif body.version is not None:
        raise HTTPException(422, f"{body.name} takes no version")
    return issue_command(request, db, who, robot_id, body.name, args)


@router.post("/robots/{robot_id}/estop", status_code=201)
def estop(robot_id: int, request: Request, db: Db, who: Agronomist) -> dict[str, Any]:
    """Emergency stop: sent ahead of any other queued command."""
    return issue_command(request, db, who, robot_id, "estop", {})


@router.get("/commands")
def list_commands(
    db: Db,
    who: Viewer,
    paging: Paging,
    robot_id: int | None = None,
    state: Literal["queued", "sent", "received", "done", "failed", "rejected", "cancelled"]
    | None = None,
) -> dict[str, Any]:
    with db.read() as conn:
        where, args = filters(("robot_id = ?", robot_id), ("state = ?", state))
        result = page(conn, "commands", where, args, "created_utc DESC", paging)
    result["items"] = [commands.public(r) for r in result["items"]]  # type: ignore[arg-type]
    return result


@router.get("/commands/{command_id}")
def get_command(command_id: str, db: Db, who: Viewer) -> dict[str, Any]:
    with db.read() as conn:
        cmd = commands.get(conn, command_id)
    if cmd is None:
        raise not_found(f"command {command_id}")
    return cmd


@router.get("/events")
def list_events(
    db: Db,
    who: Viewer,
    paging: Paging,
    robot_id: int | None = None,
    level: Literal["info", "warning", "error"] | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
) -> dict[str, Any]:
    with db.read() as conn:
        where, args = filters(
            ("robot_id = ?", robot_id),
            ("level = ?", level),
            ("time_utc >= ?", iso_param(since)),
            ("time_utc < ?", iso_param(until)),
        )
        return page(conn, "events", where, args, "time_utc DESC", paging)
