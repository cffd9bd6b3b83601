"""Runs and their interventions, as the routes and the robot link both record them."""

from __future__ import annotations

import sqlite3

from app.schemas.runs import InterventionPublic, RunPublic


def find_run(
    conn: sqlite3.Connection, run_id: str, robot_id: int | None = None
) -> RunPublic | None:
    """The run (only if it is ``robot_id``'s, when given)."""
    row = conn.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
    if row is None or (robot_id is not None and row["robot_id"] != robot_id):
        return None
    return RunPublic(**dict(row))


def record_intervention(
    conn: sqlite3.Connection,
    run: RunPublic,
    distance_along_row_m: float,
    time_utc: str,
    cause: str,
    initiated_by: str,
    note: str,
) -> InterventionPublic:
    """Store an intervention of ``run``, with the model the run started with (the metrics
    group by it), whoever reported it: the robot over its link, or a person in the tablet."""
    cur = conn.execute(
        "INSERT INTO interventions (run_id, robot_id, distance_along_row_m, time_utc, cause, "
        "initiated_by, model_version, note) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        (
            run.id,
            run.robot_id,
            distance_along_row_m,
            time_utc,
            cause,
            initiated_by,
            run.model_version,
            note,
        ),
    )
    row = conn.execute("SELECT * FROM interventions WHERE id = ?", (cur.lastrowid,)).fetchone()
    return InterventionPublic(**dict(row))
