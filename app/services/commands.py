"""Commands down to a robot: queued here, sent over its link, acknowledged by the robot.

A command's state only moves forward (queued → sent → received → done | failed | rejected),
so a late or repeated acknowledgement never undoes a later one.
"""

from __future__ import annotations

import json
import sqlite3
import uuid
from datetime import UTC, datetime
from typing import Any

from app.db import now_utc
from app.schemas.robots import CommandPublic, CommandState
from app.services import updates
from cropfollow.messages import AnswerHelpArgs, Command, DeployModelArgs, StartRunArgs

ORDER: dict[CommandState, int] = {
    "queued": 0,
    "sent": 1,
    "received": 2,
    "done": 3,
    "failed": 3,
    "rejected": 3,
    "cancelled": 3,
}


def issue(
    conn: sqlite3.Connection,
    robot_id: int,
    name: str,
    args: StartRunArgs | DeployModelArgs | AnswerHelpArgs | None,
    who: str,
) -> CommandPublic:
    if isinstance(args, DeployModelArgs) and args.generation is None:
        # every deploy carries the robot's next generation: only the newest may activate
        args = args.model_copy(update={"generation": updates.next_generation(conn, robot_id)})
    now = now_utc()
    cid = uuid.uuid4().hex
    conn.execute(
        "INSERT INTO commands (id, robot_id, name, args, state, issued_by, created_utc, "
        "updated_utc) VALUES (?, ?, ?, ?, 'queued', ?, ?, ?)",
        (cid, robot_id, name, args.model_dump_json() if args else "{}", who, now, now),
    )
    return get(conn, cid)  # type: ignore[return-value]


def public(row: sqlite3.Row) -> dict[str, Any]:
    """A stored row with its arguments parsed (the fields of ``CommandPublic``)."""
    d = dict(row)
    d["args"] = json.loads(d["args"])
    return d


def get(conn: sqlite3.Connection, command_id: str) -> CommandPublic | None:
    row = conn.execute("SELECT * FROM commands WHERE id = ?", (command_id,)).fetchone()
    return CommandPublic.model_validate(public(row)) if row else None


def wire(c: CommandPublic) -> Command:
    """A stored command as the link sends it."""
    return Command(
        id=c.id,
        name=c.name,
        args=c.args.model_dump(),
        issued_utc=datetime.fromisoformat(c.created_utc).astimezone(UTC),
    )


def to_send(conn: sqlite3.Connection, robot_id: int, resend: bool) -> list[CommandPublic]:
    """Queued commands; with ``resend`` (a new link) also those sent but never acknowledged,
    which the robot dedupes by id. An e-stop goes first whatever its age."""
    states = "('queued', 'sent')" if resend else "('queued')"
    rows = conn.execute(
        f"SELECT * FROM commands WHERE robot_id = ? AND state IN {states} "
        "ORDER BY name != 'estop', created_utc",
        (robot_id,),
    ).fetchall()
    return [CommandPublic.model_validate(public(r)) for r in rows]


def set_state(
    conn: sqlite3.Connection,
    command_id: str,
    state: CommandState,
    detail: str = "",
    robot_id: int | None = None,
) -> CommandPublic | None:
    """Move a command forward; returns it when it moved, None when the move was stale."""
    row = conn.execute("SELECT * FROM commands WHERE id = ?", (command_id,)).fetchone()
    if row is None or (robot_id is not None and row["robot_id"] != robot_id):
        return None
    if ORDER[state] <= ORDER[row["state"]]:
        return None
    conn.execute(
        "UPDATE commands SET state = ?, detail = ?, updated_utc = ? WHERE id = ?",
        (state, detail or row["detail"], now_utc(), command_id),
    )
    return get(conn, command_id)


def cancel_open(conn: sqlite3.Connection, robot_id: int, name: str, reason: str) -> int:
    cur = conn.execute(
        "UPDATE commands SET state = 'cancelled', detail = ?, updated_utc = ? "
        "WHERE robot_id = ? AND name = ? AND state = 'queued'",
        (reason, now_utc(), robot_id, name),
    )
    return cur.rowcount
