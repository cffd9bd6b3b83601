"""Robot messages into the database, each sequence number stored exactly once.

A batch is one transaction: for every envelope the (robot, seq) pair goes into ``received``
with INSERT OR IGNORE; only when it is new is the body applied. The caller acknowledges the
batch after the commit, so a crash before it means the robot resends and the dedupe drops
what had been stored — at-least-once delivery, exactly-once storage.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from pydantic import BaseModel

from app.db import Database, iso_utc, now_utc
from app.schemas.robots import TelemetrySample
from app.schemas.stream import RobotStatusEvent
from app.services import commands, rollouts
from app.services.runs import find_run, record_intervention
from cropfollow.messages import (
    CommandAckBody,
    Envelope,
    EventBody,
    InterventionBody,
    RunEndedBody,
    StatusBody,
    TelemetryBody,
)

CHUNK = 200  # envelopes per transaction (an operator's write waits for one chunk at most)


def wire_fields(body: type[BaseModel]) -> tuple[str, ...]:
    """A body's fields less its ``kind`` tag: the columns it is stored in (migrations add a
    column for each; tests/app/test_migrations.py checks that none is missing)."""
    return tuple(name for name in body.model_fields if name != "kind")


TELEMETRY_COLUMNS = wire_fields(TelemetryBody)  # in the telemetry table
STATUS_COLUMNS = wire_fields(StatusBody)  # the robot's last status, in the robots table


@dataclass
class IngestResult:
    up_to_seq: int
    stored: int
    duplicates: int
    published: list[tuple[str, BaseModel | Callable[[], BaseModel]]] = field(default_factory=list)
    wake: list[int] = field(default_factory=list)


def _apply(
    conn: sqlite3.Connection, robot_id: int, env: Envelope, out: IngestResult, steps: set[int]
) -> None:
    body, t = env.body, iso_utc(env.time_utc)
    if isinstance(body, TelemetryBody):
        conn.execute(
            f"INSERT INTO telemetry (robot_id, seq, time_utc, {', '.join(TELEMETRY_COLUMNS)}) "
            f"VALUES (?, ?, ?{', ?' * len(TELEMETRY_COLUMNS)})",
            (robot_id, env.seq, t, *(getattr(body, c) for c in TELEMETRY_COLUMNS)),
        )
        if body.run_id is not None and body.distance_along_row_m is not None:
            conn.execute(
                "UPDATE runs SET distance_m = MAX(distance_m, ?) WHERE id = ? AND robot_id = ? "
                "AND ended_utc IS NULL",
                (body.distance_along_row_m, body.run_id, robot_id),
            )
        sample = partial(
            _from_body, TelemetrySample, body, robot_id=robot_id, seq=env.seq, time_utc=t
        )
        out.published.append((f"telemetry:{robot_id}", sample))  # built if someone listens
    elif isinstance(body, StatusBody):
        cur = conn.execute(
            f"UPDATE robots SET {', '.join(f'{c} = ?' for c in STATUS_COLUMNS)}, status_seq = ? "
            "WHERE id = ? AND status_seq < ?",
            (*(getattr(body, c) for c in STATUS_COLUMNS), env.seq, robot_id, env.seq),
        )
        if cur.rowcount:  # a status older than the one stored is kept but not the latest
            steps.add(robot_id)
            status = partial(_from_body, RobotStatusEvent, body, robot_id=robot_id, time_utc=t)
            out.published.append(("fleet", status))
    elif isinstance(body, InterventionBody):
        run = find_run(conn, body.run_id, robot_id)
        if run is None:  # stored as an event so that nothing a robot sends is lost
            _event(
                conn,
                robot_id,
                t,
                "warning",
                "intervention_for_unknown_run",
                body.model_dump(exclude={"kind"}),
            )
            return
        row = record_intervention(
            conn, run, body.distance_along_row_m, t, body.cause, "robot", body.note
        )
        out.published.append(("interventions", row))
    elif isinstance(body, RunEndedBody):
        conn.execute(
            "UPDATE runs SET ended_utc = ?, distance_m = ?, end_reason = ? WHERE id = ? "
            "AND robot_id = ? AND ended_utc IS NULL",
            (t, body.distance_driven_m, body.end_reason, body.run_id, robot_id),
        )
        ended = find_run(conn, body.run_id, robot_id)
        if ended is not None:
            out.published.append(("runs", ended))
    elif isinstance(body, EventBody):
        _event(conn, robot_id, t, body.level, body.name, body.detail)
    elif isinstance(body, CommandAckBody):
        moved = commands.set_state(conn, body.command_id, body.state, body.detail, robot_id)
        if moved is not None:
            steps.add(robot_id)
            out.published.append(("commands", moved))


def _from_body(event: type[BaseModel], body: BaseModel, **stamps: Any) -> BaseModel:
    """A stream event of a wire body: its fields (less ``kind``) and where it came from."""
    return event(**stamps, **body.model_dump(exclude={"kind"}))


def _event(
    conn: sqlite3.Connection, robot_id: int, t: str, level: str, name: str, detail: dict[str, Any]
) -> None:
    conn.execute(
        "INSERT INTO events (robot_id, time_utc, level, name, detail) VALUES (?, ?, ?, ?, ?)",
        (robot_id, t, level, name, json.dumps(detail, default=str)),
    )


def ingest(db: Database, robot_id: int, envelopes: list[Envelope]) -> IngestResult:
    """Store a batch; ``up_to_seq`` of the result is the robot's contiguous stored sequence:
    every message up to it is stored, so the robot may drop them from its outbox.

    The batch is committed in chunks of ``CHUNK`` so that an operator's write (an e-stop)
    never waits behind a whole backlog; the ack follows the last chunk, and a crash between
    chunks only makes the robot resend what the dedupe then drops."""
    out = IngestResult(0, 0, 0)
    steps: set[int] = set()
    for start in range(0, len(envelopes), CHUNK):
        with db.write() as conn:
            for env in envelopes[start : start + CHUNK]:
                new = conn.execute(
                    "INSERT OR IGNORE INTO received (robot_id, seq) VALUES (?, ?)",
                    (robot_id, env.seq),
                ).rowcount
                if not new:
                    out.duplicates += 1
                    continue
                out.stored += 1
                _apply(conn, robot_id, env, out, steps)
            out.up_to_seq = _advance_stored_seq(conn, robot_id)
            if start + CHUNK >= len(envelopes):
                for rid in steps:
                    woken, stepped = rollouts.step_for_robot(conn, rid)
                    out.wake += woken
                    out.published += [("rollouts", rollouts.get(conn, r)) for r in stepped]  # type: ignore[misc]
    return out


def _advance_stored_seq(conn: sqlite3.Connection, robot_id: int) -> int:
    """Move the robot's stored_seq over every sequence number now stored without a gap."""
    cur = int(conn.execute("SELECT stored_seq FROM robots WHERE id = ?", (robot_id,)).fetchone()[0])
    ahead = conn.execute(
        "SELECT seq FROM received WHERE robot_id = ? AND seq > ? ORDER BY seq", (robot_id, cur)
    )
    for (seq,) in ahead:
        if seq != cur + 1:
            break
        cur = seq
    conn.execute(
        "UPDATE robots SET last_seen_utc = ?, stored_seq = ? WHERE id = ?",
        (now_utc(), cur, robot_id),
    )
    return cur


def touch(db: Database, robot_id: int) -> int:
    """Mark a robot seen (it connected); returns the highest sequence stored for it."""
    with db.write() as conn:
        conn.execute("UPDATE robots SET last_seen_utc = ? WHERE id = ?", (now_utc(), robot_id))
        return int(
            conn.execute("SELECT stored_seq FROM robots WHERE id = ?", (robot_id,)).fetchone()[0]
        )
