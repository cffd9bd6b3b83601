"""Robot messages into the database, each sequence number of each outbox stored exactly once.

A batch is one transaction: for every envelope the (outbox, seq) pair goes into ``received``
with INSERT OR IGNORE; only when it is new is the body applied. The caller acknowledges the
batch after the commit, so a crash before it means the robot resends and the dedupe drops
what had been stored — at-least-once delivery, exactly-once storage.

Sequence numbers are counted per outbox (``outboxes``: a robot and the id its outbox named
in the hello; '' for a robot that names none), so a reflashed robot's new outbox, which
starts again at 1, is a new sequence rather than a run of duplicates. Each transaction
re-checks the sender's key first: once a key is replaced or its robot disabled, nothing more
it sends is stored.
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
from app.services import commands, rollouts, updates
from app.services import help as help_requests
from app.services.links import Closing
from app.services.robots import revoked
from app.services.runs import find_run, record_intervention
from cropfollow.messages import (
    CommandAckBody,
    Envelope,
    EventBody,
    HelpRequestBody,
    InterventionBody,
    RunEndedBody,
    StatusBody,
    TelemetryBody,
    UpdateStateBody,
)

CHUNK = 200  # envelopes per transaction (an operator's write waits for one chunk at most)
LEGACY_OUTBOX = ""  # the outbox of a robot whose hello names none (agents before outbox ids)


class RevokedError(PermissionError):
    """The sender's key no longer speaks for its robot; ``closing`` says why, as a link's
    close code and reason."""

    def __init__(self, closing: Closing) -> None:
        super().__init__(closing.reason)
        self.closing = closing


@dataclass(frozen=True)
class Sender:
    """Who a batch comes from: the robot, the keyed hash of the key it presented (checked
    again in every transaction) and the outbox its sequence numbers belong to."""

    robot_id: int
    key_hash: str
    outbox_id: str = LEGACY_OUTBOX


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
    conn: sqlite3.Connection,
    robot_id: int,
    outbox: int,
    env: Envelope,
    out: IngestResult,
    steps: set[int],
    moved: set[int],
) -> None:
    """Apply one new envelope; ``steps`` collects the robots whose rollouts to step,
    ``moved`` the rollouts a robot's report changed (published even if not stepped)."""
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
        # newer by seq in the same outbox, or from another outbox (the one it now speaks by)
        cur = conn.execute(
            f"UPDATE robots SET {', '.join(f'{c} = ?' for c in STATUS_COLUMNS)}, status_seq = ?, "
            "status_outbox = ? WHERE id = ? AND (status_seq < ? OR status_outbox IS NOT ?)",
            (
                *(getattr(body, c) for c in STATUS_COLUMNS),
                env.seq,
                outbox,
                robot_id,
                env.seq,
                outbox,
            ),
        )
        if cur.rowcount:  # a status older than the one stored is kept but not the latest
            steps.add(robot_id)
            status = partial(_from_body, RobotStatusEvent, body, robot_id=robot_id, time_utc=t)
            out.published.append(("fleet", status))
            if body.run_id is None:
                # on no run, after its requests in outbox order: a request still open lost
                # its run's end (the robot restarted mid-run); nobody can answer it now
                out.published += help_requests.end_orphaned(conn, robot_id, body.mode)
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
            # requests no one answered before the run ended: interventions all the same
            out.published += help_requests.end_open(conn, robot_id, body.run_id, body.end_reason)
    elif isinstance(body, HelpRequestBody):
        stored = help_requests.store_request(conn, robot_id, body, t)
        if stored is None:  # kept as an event, as an intervention of an unknown run is
            _event(
                conn,
                robot_id,
                t,
                "warning",
                "help_request_for_unknown_run",
                body.model_dump(exclude={"kind"}),
            )
            return
        out.published += stored
    elif isinstance(body, EventBody):
        _event(conn, robot_id, t, body.level, body.name, body.detail)
    elif isinstance(body, CommandAckBody):
        acked = commands.set_state(conn, body.command_id, body.state, body.detail, robot_id)
        if acked is not None:
            steps.add(robot_id)
            out.published.append(("commands", acked))
    elif isinstance(body, UpdateStateBody):
        # the tablet sees it on the rollouts topic: the rollout with this robot's new state
        moved.update(updates.store(conn, robot_id, outbox, env.seq, t, body))
        steps.add(robot_id)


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


def ingest(db: Database, sender: Sender, envelopes: list[Envelope]) -> IngestResult:
    """Store a batch; ``up_to_seq`` of the result is the outbox's contiguous stored sequence:
    every message up to it is stored, so the robot may drop them from its outbox.

    The batch is committed in chunks of ``CHUNK`` so that an operator's write (an e-stop)
    never waits behind a whole backlog; the ack follows the last chunk, and a crash between
    chunks only makes the robot resend what the dedupe then drops. RevokedError when the
    sender's key no longer holds (chunks committed before that stay stored, unacknowledged)."""
    robot_id = sender.robot_id
    out = IngestResult(0, 0, 0)
    steps: set[int] = set()
    moved: set[int] = set()
    for start in range(0, len(envelopes), CHUNK):
        with db.write() as conn:
            closing = revoked(conn, robot_id, sender.key_hash)
            if closing is not None:
                raise RevokedError(closing)
            outbox = outbox_key(conn, robot_id, sender.outbox_id)
            for env in envelopes[start : start + CHUNK]:
                new = conn.execute(
                    "INSERT OR IGNORE INTO received (outbox, seq) VALUES (?, ?)",
                    (outbox, env.seq),
                ).rowcount
                if not new:
                    out.duplicates += 1
                    continue
                out.stored += 1
                _apply(conn, robot_id, outbox, env, out, steps, moved)
            out.up_to_seq = _advance_stored_seq(conn, robot_id, outbox)
            if start + CHUNK >= len(envelopes):
                for rid in steps:
                    woken, stepped = rollouts.step_for_robot(conn, rid)
                    out.wake += woken
                    moved.update(stepped)
                out.published += [("rollouts", rollouts.get(conn, r)) for r in sorted(moved)]  # type: ignore[misc]
    return out


def outbox_key(conn: sqlite3.Connection, robot_id: int, outbox_id: str) -> int:
    """The row of the robot's outbox ``outbox_id`` in ``outboxes``, made when first heard."""
    now = now_utc()
    conn.execute(
        "INSERT OR IGNORE INTO outboxes (robot_id, outbox_id, first_seen_utc, last_seen_utc) "
        "VALUES (?, ?, ?, ?)",
        (robot_id, outbox_id, now, now),
    )
    return int(
        conn.execute(
            "SELECT id FROM outboxes WHERE robot_id = ? AND outbox_id = ?", (robot_id, outbox_id)
        ).fetchone()[0]
    )


def _advance_stored_seq(conn: sqlite3.Connection, robot_id: int, outbox: int) -> int:
    """Move the outbox's stored_seq over every sequence number now stored without a gap; the
    robot's row shows the stored_seq of the outbox it was last heard from."""
    cur = int(conn.execute("SELECT stored_seq FROM outboxes WHERE id = ?", (outbox,)).fetchone()[0])
    ahead = conn.execute(
        "SELECT seq FROM received WHERE outbox = ? AND seq > ? ORDER BY seq", (outbox, cur)
    )
    for (seq,) in ahead:
        if seq != cur + 1:
            break
        cur = seq
    now = now_utc()
    conn.execute(
        "UPDATE outboxes SET stored_seq = ?, last_seen_utc = ? WHERE id = ?", (cur, now, outbox)
    )
    conn.execute(
        "UPDATE robots SET last_seen_utc = ?, stored_seq = ? WHERE id = ?", (now, cur, robot_id)
    )
    return cur


def touch(db: Database, sender: Sender) -> int:
    """Mark a robot seen (it connected); returns the outbox's contiguous stored sequence.
    RevokedError when the key no longer holds (it was checked at the handshake)."""
    with db.write() as conn:
        closing = revoked(conn, sender.robot_id, sender.key_hash)
        if closing is not None:
            raise RevokedError(closing)
        outbox = outbox_key(conn, sender.robot_id, sender.outbox_id)
        stored = int(
            conn.execute("SELECT stored_seq FROM outboxes WHERE id = ?", (outbox,)).fetchone()[0]
        )
        conn.execute(
            "UPDATE robots SET last_seen_utc = ?, stored_seq = ? WHERE id = ?",
            (now_utc(), stored, sender.robot_id),
        )
        return stored
