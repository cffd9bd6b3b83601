"""Runs (started from a tablet, ended by the robot) and interventions."""

from __future__ import annotations

import uuid
from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Request, status

from app.db import iso_param, now_utc
from app.deps import Agronomist, Db, Viewer, audit, not_found
from app.live import send
from app.pagination import Page, Paging, filters, page
from app.routes.metrics import SelectedRuns
from app.schemas.metrics import Group
from app.schemas.runs import (
    InterventionCreate,
    InterventionPublic,
    RunCreate,
    RunDetail,
    RunStarted,
)
from app.services import commands
from app.services.metrics import RUN_JOINS, RUNS_JOINED, RunSelection
from app.services.robots import robot_row
from app.services.runs import find_run, record_intervention
from cropfollow.messages import InterventionCause, StartRunArgs, System

router = APIRouter(tags=["runs"])


@router.post("/robots/{robot_id}/runs", status_code=201)
def start_run(
    robot_id: int, body: RunCreate, request: Request, db: Db, who: Agronomist
) -> RunStarted:
    """Record a run and send the robot ``start_run``; the robot ends it (run_ended)."""
    with db.write() as conn:
        robot = robot_row(conn, robot_id)
        if conn.execute("SELECT 1 FROM fields WHERE id = ?", (body.field_id,)).fetchone() is None:
            raise HTTPException(422, f"field {body.field_id} does not exist; add it first")
        if robot["estop"]:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"robot {robot['name']} is e-stopped; reset the e-stop before starting a run",
            )
        active = conn.execute(
            "SELECT id FROM runs WHERE robot_id = ? AND ended_utc IS NULL", (robot_id,)
        ).fetchone()
        if active is not None:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                f"robot {robot['name']} is on run {active['id']}; stop it first",
            )
        run_id = uuid.uuid4().hex
        conn.execute(
            "INSERT INTO runs (id, robot_id, field_id, row, growth_stage, system, speed_mps, "
            "model_version, started_utc, started_by) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                run_id,
                robot_id,
                body.field_id,
                body.row,
                body.growth_stage,
                body.system,
                body.speed_mps,
                robot["model_version"],
                now_utc(),
                who.label,
            ),
        )
        args = StartRunArgs(run_id=run_id, **body.model_dump())
        cmd = commands.issue(conn, robot_id, "start_run", args, who.label)
        audit(conn, who, "run.start", f"robot:{robot['name']}", run_id=run_id, command_id=cmd.id)
        run = find_run(conn, run_id)
    assert run is not None  # inserted above, in this transaction
    send(request, [robot_id], ("commands", cmd), ("runs", run))
    return RunStarted(**run.model_dump(), command=cmd)


@router.get("/runs")
def list_runs(db: Db, who: Viewer, paging: Paging, selected: SelectedRuns) -> Page[RunDetail]:
    """Runs, newest first, each with its count of interventions; with ``group_by`` and
    ``group``, the runs one metrics group counted."""
    with db.read() as conn:
        where, args = selected.where()
        return page(
            conn,
            RUNS_JOINED,
            where,
            args,
            "r.started_utc DESC",
            paging,
            RunDetail,
            "r.*, (SELECT COUNT(*) FROM interventions i WHERE i.run_id = r.id) AS interventions",
        )


@router.get("/runs/{run_id}")
def get_run(run_id: str, db: Db, who: Viewer) -> RunDetail:
    with db.read() as conn:
        run = find_run(conn, run_id)
        if run is None:
            raise not_found(f"run {run_id}")
        n = conn.execute(
            "SELECT COUNT(*) FROM interventions WHERE run_id = ?", (run_id,)
        ).fetchone()[0]
    return RunDetail(**run.model_dump(), interventions=n)


@router.post("/runs/{run_id}/interventions", status_code=201)
def log_intervention(
    run_id: str, body: InterventionCreate, request: Request, db: Db, who: Agronomist
) -> InterventionPublic:
    """An intervention logged by a person at the field edge."""
    with db.write() as conn:
        run = find_run(conn, run_id)
        if run is None:
            raise not_found(f"run {run_id}")
        row = record_intervention(
            conn, run, body.distance_along_row_m, now_utc(), body.cause, who.label, body.note
        )
        audit(conn, who, "intervention.log", f"run:{run_id}", cause=body.cause)
    send(request, [], ("interventions", row))
    return row


@router.get("/interventions")
def list_interventions(
    db: Db,
    who: Viewer,
    paging: Paging,
    run_id: str | None = None,
    robot_id: int | None = None,
    model_version: str | None = None,
    cause: InterventionCause | None = None,
    since: Annotated[datetime | None, Query(description="interventions at or after")] = None,
    until: Annotated[datetime | None, Query(description="interventions before")] = None,
    field_id: Annotated[int | None, Query(description="of runs in this field")] = None,
    growth_stage: Literal["early", "late"] | None = None,
    system: System | None = None,
    run_since: Annotated[datetime | None, Query(description="of runs started at or after")] = None,
    run_until: Annotated[datetime | None, Query(description="of runs started before")] = None,
    group_by: Annotated[Group | None, Query(description="with group: of one metrics group")] = None,
    group: Annotated[str | None, Query(max_length=200)] = None,
) -> Page[InterventionPublic]:
    """Interventions, newest first. The run filters (``field_id`` … ``group``) select the runs
    as ``GET /metrics/m-per-intervention`` does (``run_since`` / ``run_until`` are its
    ``since`` / ``until``), so the list holds exactly the interventions a group counted."""
    try:
        selected = RunSelection(
            robot_id=robot_id,
            field_id=field_id,
            model_version=model_version,
            growth_stage=growth_stage,
            system=system,
            since=iso_param(run_since),
            until=iso_param(run_until),
            group_by=group_by,
            group=group,
        )
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc
    with db.read() as conn:
        where, args = selected.where()
        more, more_args = filters(
            ("i.run_id = ?", run_id),
            ("i.cause = ?", cause),
            ("i.time_utc >= ?", iso_param(since)),
            ("i.time_utc < ?", iso_param(until)),
        )
        return page(
            conn,
            f"interventions i JOIN runs r ON r.id = i.run_id {RUN_JOINS}",
            where + more,
            args + more_args,
            "i.time_utc DESC, i.id DESC",
            paging,
            InterventionPublic,
            "i.*",
        )
