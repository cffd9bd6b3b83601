"""Help requests as the link stores them and people answer them.

A robot's ``HelpRequestBody`` is stored once per (robot, help id), whatever the link resends.
A person's answer, in the caller's transaction, marks the request answered, records it as an
intervention (cause from the robot, note from the person) and queues the ``answer_help``
command that tells the robot. When a run ends, its requests still open are ``ended`` and
recorded as interventions noted "unanswered", so no request is lost from metres per
intervention. The robot never sends an intervention of its own for a request: each is
counted once, here.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from app.db import now_utc
from app.schemas.help import HelpRequestPublic
from app.schemas.robots import CommandPublic
from app.schemas.runs import InterventionPublic
from app.services import commands
from app.services.runs import find_run, record_intervention
from cropfollow.messages import AnswerHelpArgs, HelpAnswer, HelpRequestBody

# The list's table: each request with its robot's name.
TABLE_SQL = "help_requests h JOIN robots r ON r.id = h.robot_id"
COLUMNS = "h.*, r.name AS robot_name"


class HelpConflictError(ValueError):
    """The request cannot take this answer (already answered or ended, or not accepted)."""


@dataclass(frozen=True)
class Answered:
    request: HelpRequestPublic
    intervention: InterventionPublic
    command: CommandPublic


def _seconds_between(start_utc: str, end_utc: str | None) -> float:
    end = datetime.fromisoformat(end_utc) if end_utc else datetime.now(UTC)
    # never negative: asked_utc is the robot's clock, the end the server's
    return max(0.0, (end - datetime.fromisoformat(start_utc)).total_seconds())


def public(row: sqlite3.Row) -> dict[str, Any]:
    """A joined row (``COLUMNS``) as ``HelpRequestPublic``'s fields, with the time waited."""
    d = dict(row)
    d["accepts"] = json.loads(d["accepts"])
    d["waited_s"] = _seconds_between(d["asked_utc"], d["answered_utc"] or d["ended_utc"])
    return d


def get(conn: sqlite3.Connection, request_id: int) -> HelpRequestPublic | None:
    row = conn.execute(
        f"SELECT {COLUMNS} FROM {TABLE_SQL} WHERE h.id = ?", (request_id,)
    ).fetchone()
    return HelpRequestPublic.model_validate(public(row)) if row else None


def _by_help_id(conn: sqlite3.Connection, robot_id: int, help_id: str) -> HelpRequestPublic:
    row = conn.execute(
        "SELECT id FROM help_requests WHERE robot_id = ? AND help_id = ?", (robot_id, help_id)
    ).fetchone()
    out = get(conn, int(row["id"]))
    assert out is not None  # found by id in this transaction
    return out


def store_request(
    conn: sqlite3.Connection, robot_id: int, body: HelpRequestBody, asked_utc: str
) -> list[tuple[str, Any]] | None:
    """Store a robot's request (once per help id); the stream events to publish. A request
    of a run that has already ended is stored ended, as an intervention (nothing to answer);
    None for a run the server does not know (of another robot, or never started here)."""
    run = find_run(conn, body.run_id, robot_id)
    if run is None:
        return None
    inserted = conn.execute(
        "INSERT OR IGNORE INTO help_requests (robot_id, run_id, help_id, distance_along_row_m, "
        "cause, reason, accepts, asked_utc) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        (
            robot_id,
            body.run_id,
            body.help_id,
            body.distance_along_row_m,
            body.cause,
            body.reason,
            json.dumps(list(dict.fromkeys(body.accepts))),
            asked_utc,
        ),
    ).rowcount
    if not inserted:  # the same request again (a new outbox resending it): stored already
        return []
    if run.ended_utc is not None:
        return end_open(conn, robot_id, run.id, run.end_reason or "ended")
    return [("help", _by_help_id(conn, robot_id, body.help_id))]


def end_open(
    conn: sqlite3.Connection, robot_id: int, run_id: str, end_reason: str
) -> list[tuple[str, Any]]:
    """The run ended: its open requests become ``ended``, each an intervention at its own
    place and time noted "unanswered"; the stream events to publish."""
    run = find_run(conn, run_id, robot_id)
    if run is None:
        return []
    open_rows = conn.execute(
        "SELECT * FROM help_requests WHERE robot_id = ? AND run_id = ? AND state = 'open' "
        "ORDER BY id",
        (robot_id, run_id),
    ).fetchall()
    out: list[tuple[str, Any]] = []
    now = now_utc()
    for row in open_rows:
        note = f"unanswered: the run ended ({end_reason})"
        iv = record_intervention(
            conn, run, row["distance_along_row_m"], row["asked_utc"], row["cause"], "robot", note
        )
        conn.execute(
            "UPDATE help_requests SET state = 'ended', note = ?, ended_utc = ?, "
            "intervention_id = ? WHERE id = ?",
            (note, now, iv.id, row["id"]),
        )
        out += [("interventions", iv), ("help", get(conn, row["id"]))]
    return out


def end_orphaned(conn: sqlite3.Connection, robot_id: int, mode: str) -> list[tuple[str, Any]]:
    """The robot reports no run (``mode``) while requests of its runs are still open: their
    runs' ends never arrived (a restart mid-run). Each is ended as ``end_open`` ends them."""
    runs = conn.execute(
        "SELECT DISTINCT run_id FROM help_requests WHERE robot_id = ? AND state = 'open'",
        (robot_id,),
    ).fetchall()
    out: list[tuple[str, Any]] = []
    for (run_id,) in runs:
        out += end_open(conn, robot_id, run_id, f"the robot reported {mode} with no run")
    return out


def answer(
    conn: sqlite3.Connection, request_id: int, reply: HelpAnswer, note: str, who: str
) -> Answered | None:
    """Answer an open request: the row answered, an intervention with the person's note, and
    the ``answer_help`` command queued to its robot. None when there is no such request;
    HelpConflictError when it is not open or the robot does not accept this answer."""
    req = get(conn, request_id)
    if req is None:
        return None
    if req.state != "open":
        by = f" by {req.answered_by}" if req.answered_by else ""
        raise HelpConflictError(
            f"help request {request_id} is {req.state} already{by} ({req.note or req.answer}); "
            "nothing more to answer"
        )
    if reply not in req.accepts:
        raise HelpConflictError(
            f"robot {req.robot_name} does not accept {reply!r} for this request; it accepts "
            f"{', '.join(req.accepts)}"
        )
    run = find_run(conn, req.run_id, req.robot_id)
    assert run is not None  # a request is stored only for a known run (REFERENCES runs)
    iv = record_intervention(
        conn, run, req.distance_along_row_m, req.asked_utc, req.cause, who, note or reply
    )
    cmd = commands.issue(
        conn,
        req.robot_id,
        "answer_help",
        AnswerHelpArgs(help_id=req.help_id, answer=reply, note=note),
        who,
    )
    conn.execute(
        "UPDATE help_requests SET state = 'answered', answer = ?, note = ?, answered_by = ?, "
        "answered_utc = ?, intervention_id = ?, command_id = ? WHERE id = ?",
        (reply, note, who, now_utc(), iv.id, cmd.id, request_id),
    )
    out = get(conn, request_id)
    assert out is not None
    return Answered(out, iv, cmd)
