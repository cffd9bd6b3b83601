"""Robots: register (key shown once), status with online/stale/offline, telemetry, commands."""

from __future__ import annotations

import sqlite3
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Query, Request, status

from app.db import iso_param
from app.deps import Admin, Agronomist, Config, Db, Principal, Viewer, audit, not_found
from app.live import send
from app.pagination import Page, Paging, filters, page
from app.schemas.robots import (
    CommandCreate,
    CommandPublic,
    CommandState,
    EventPublic,
    Liveness,
    RobotCreate,
    RobotCreated,
    RobotKey,
    RobotPublic,
    RobotRun,
    RobotUpdate,
    TelemetryPublic,
)
from app.security import keyed_hash, new_robot_key
from app.services import commands, rollouts
from app.services.links import CLOSE_FORBIDDEN, CLOSE_UNAUTHORISED
from app.services.robots import ROBOT_COLUMNS, create_robot, describe, robot_row
from cropfollow.messages import DeployModelArgs

router = APIRouter(tags=["robots"])


def public(
    row: sqlite3.Row | dict[str, Any], request: Request, run: RobotRun | None = None
) -> RobotPublic:
    state = request.app.state
    described = describe(row, state.settings, state.links.connected(row["id"]))
    return RobotPublic(**described, run=run)


def open_runs(conn: sqlite3.Connection, robot_id: int | None = None) -> dict[int, RobotRun]:
    """The run each robot is on (started, not ended), by robot id: one query for the fleet."""
    where, args = ("AND r.robot_id = ?", (robot_id,)) if robot_id is not None else ("", ())
    rows = conn.execute(
        "SELECT r.id, r.robot_id, r.field_id, f.name AS field_name, r.row, r.growth_stage, "
        "r.speed_mps, r.started_utc FROM runs r JOIN fields f ON f.id = r.field_id "
        f"WHERE r.ended_utc IS NULL {where} ORDER BY r.started_utc",
        args,
    ).fetchall()
    # a robot has one open run (start_run refuses a second); the latest wins if not
    runs = {}
    for row in rows:
        fields = dict(row)
        runs[fields.pop("robot_id")] = RobotRun(**fields)
    return runs


@router.get("/robots")
def list_robots(
    request: Request,
    db: Db,
    who: Viewer,
    paging: Paging,
    link: Annotated[Liveness | None, Query()] = None,
) -> Page[RobotPublic]:
    """Every robot with its last status; ``link`` is derived from when it was last heard
    (so the filter runs here, before the page is cut: a fleet is tens of robots, not millions)."""
    with db.read() as conn:
        rows = conn.execute(f"SELECT {ROBOT_COLUMNS} FROM robots ORDER BY id").fetchall()
        runs = open_runs(conn)
    items = [public(r, request, runs.get(r["id"])) for r in rows]
    if link is not None:
        items = [r for r in items if r.link == link]
    return Page[RobotPublic](
        items=items[paging.offset : paging.offset + paging.limit],
        total=len(items),
        limit=paging.limit,
        offset=paging.offset,
    )


@router.post("/robots", status_code=201)
def add_robot(
    body: RobotCreate, db: Db, who: Admin, settings: Config, request: Request
) -> RobotCreated:
    """Register a robot. Its key is in this answer only: put it on the robot now."""
    with db.write() as conn:
        try:
            row, key = create_robot(conn, body.name, settings.secret)
        except ValueError as exc:
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
        audit(conn, who, "robot.create", f"robot:{body.name}")
    return RobotCreated(**public(row, request).model_dump(), key=key)


@router.get("/robots/{robot_id}")
def get_robot(robot_id: int, request: Request, db: Db, who: Viewer) -> RobotPublic:
    with db.read() as conn:
        return public(robot_row(conn, robot_id), request, open_runs(conn, robot_id).get(robot_id))


@router.patch("/robots/{robot_id}")
def update_robot(
    robot_id: int, body: RobotUpdate, request: Request, db: Db, who: Admin
) -> RobotPublic:
    with db.write() as conn:
        row = robot_row(conn, robot_id)
        conn.execute("UPDATE robots SET disabled = ? WHERE id = ?", (body.disabled, robot_id))
        audit(conn, who, "robot.update", f"robot:{row['name']}", disabled=body.disabled)
        out = robot_row(conn, robot_id)
        run = open_runs(conn, robot_id).get(robot_id)
    if body.disabled:  # after the commit: its link ends now, and its batches are refused
        request.app.state.links.revoke(
            robot_id, CLOSE_FORBIDDEN, f"robot {row['name']} was disabled by an administrator"
        )
    return public(out, request, run)


@router.post("/robots/{robot_id}/key")
def rotate_key(robot_id: int, request: Request, db: Db, who: Admin, settings: Config) -> RobotKey:
    """A new key for the robot; the old one stops working at once: a link open with it is
    closed (4401) and nothing more it sends is stored."""
    with db.write() as conn:
        row = robot_row(conn, robot_id)
        key = new_robot_key(robot_id)
        conn.execute(
            "UPDATE robots SET key_hash = ? WHERE id = ?",
            (keyed_hash(settings.secret, key), robot_id),
        )
        audit(conn, who, "robot.rotate_key", f"robot:{row['name']}")
    request.app.state.links.revoke(
        robot_id, CLOSE_UNAUTHORISED, "this robot was issued a new key: reconnect with it"
    )
    return RobotKey(id=robot_id, name=row["name"], key=key)


@router.get("/robots/{robot_id}/telemetry")
def telemetry(
    robot_id: int,
    db: Db,
    who: Viewer,
    paging: Paging,
    run_id: str | None = None,
    since: Annotated[datetime | None, Query(description="ISO time, inclusive")] = None,
    until: Annotated[datetime | None, Query(description="ISO time, exclusive")] = None,
) -> Page[TelemetryPublic]:  # type: ignore[valid-type]
    with db.read() as conn:
        robot_row(conn, robot_id)
        where, args = filters(
            ("robot_id = ?", robot_id),
            ("run_id = ?", run_id),
            ("time_utc >= ?", iso_param(since)),
            ("time_utc < ?", iso_param(until)),
        )
        return page(
            conn, "telemetry", where, args, "time_utc DESC, seq DESC", paging, TelemetryPublic
        )


def issue_command(
    request: Request,
    db: Db,
    who: Principal,
    robot_id: int,
    name: str,
    args: DeployModelArgs | None = None,
    reason: str = "",
) -> CommandPublic:
    # an e-stop takes the writer's fast lane and is handed straight to the robot's link
    urgent = name == "estop"
    with db.write(urgent=urgent) as conn:
        row = robot_row(conn, robot_id)
        cmd = commands.issue(conn, robot_id, name, args, who.label)
        detail = args.model_dump() if args else {}
        if reason:
            detail["reason"] = reason
        audit(conn, who, f"command.{name}", f"robot:{row['name']}", command_id=cmd.id, **detail)
    if urgent:
        request.app.state.links.push_urgent(robot_id, commands.wire(cmd))
    send(request, [robot_id], ("commands", cmd))
    return cmd


@router.post("/robots/{robot_id}/commands", status_code=201)
def command(
    robot_id: int, body: CommandCreate, request: Request, db: Db, who: Agronomist
) -> CommandPublic:
    """pause, resume, stop, estop, reset_estop (agronomists); deploy_model (admins).

    Start a run with POST /robots/{robot_id}/runs, which records the run."""
    args = None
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
    return issue_command(request, db, who, robot_id, body.name, args, body.reason)


@router.post("/robots/{robot_id}/estop", status_code=201)
def estop(robot_id: int, request: Request, db: Db, who: Agronomist) -> CommandPublic:
    """Emergency stop: sent ahead of any other queued command."""
    return issue_command(request, db, who, robot_id, "estop")


@router.get("/commands")
def list_commands(
    db: Db,
    who: Viewer,
    paging: Paging,
    robot_id: int | None = None,
    state: CommandState | None = None,
) -> Page[CommandPublic]:
    with db.read() as conn:
        where, args = filters(("robot_id = ?", robot_id), ("state = ?", state))
        return page(
            conn,
            "commands",
            where,
            args,
            "created_utc DESC",
            paging,
            CommandPublic,
            convert=commands.public,
        )


@router.get("/commands/{command_id}")
def get_command(command_id: str, db: Db, who: Viewer) -> CommandPublic:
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
) -> Page[EventPublic]:
    with db.read() as conn:
        where, args = filters(
            ("robot_id = ?", robot_id),
            ("level = ?", level),
            ("time_utc >= ?", iso_param(since)),
            ("time_utc < ?", iso_param(until)),
        )
        return page(conn, "events", where, args, "time_utc DESC", paging, EventPublic)
