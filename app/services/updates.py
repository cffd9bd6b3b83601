"""The robot's model updater as the server keeps it: each robot's latest updater state, the
states it reached, and the generation each deploy carries.

Generations: every ``deploy_model`` the server issues gets the robot's next generation
(``robots.deploy_generation`` + 1, in the transaction that queues the command), so a newer
deploy to a robot always carries a higher number than any before it, whichever rollout (or
operator) sent it; the robot activates only the newest and cancels an older one in progress.
A report of a generation above the counter (a database restored from a backup) raises the
counter to it, so the next deploy is still the newest.

A report for a rollout (``rollout_id``) is also written on that rollout's row for the robot,
when it is about the deploy the rollout sent last: the same generation, or (a robot that
echoes none) the version the row waits for. ``rollouts.step`` reads it from there.
"""

from __future__ import annotations

import sqlite3

from app.db import now_utc
from app.schemas.rollouts import RobotUpdater, RobotUpdateReport, UpdateReport
from cropfollow.messages import UpdateStateBody

# The columns of update_states that hold the wire body's fields (every field but ``kind``).
UPDATE_COLUMNS = tuple(name for name in UpdateStateBody.model_fields if name != "kind")
HISTORY_SHOWN = 50  # states GET /robots/{id}/updater lists: a few deploys' worth


def next_generation(conn: sqlite3.Connection, robot_id: int) -> int:
    """The generation of a new deploy to the robot: one more than any before (from 1)."""
    row = conn.execute(
        "UPDATE robots SET deploy_generation = deploy_generation + 1 WHERE id = ? "
        "RETURNING deploy_generation",
        (robot_id,),
    ).fetchone()
    if row is None:
        raise ValueError(f"robot {robot_id} does not exist")
    return int(row[0])


def store(
    conn: sqlite3.Connection,
    robot_id: int,
    outbox: int,
    seq: int,
    time_utc: str,
    body: UpdateStateBody,
) -> list[int]:
    """Keep a report: the robot's latest (if newer), its history (if a new state) and its
    rollout's row (if about that row's deploy). Returns the rollouts whose row changed."""
    now = now_utc()
    before = conn.execute(
        "SELECT version, state, generation, detail FROM update_states WHERE robot_id = ?",
        (robot_id,),
    ).fetchone()
    values = [getattr(body, c) for c in UPDATE_COLUMNS]
    conn.execute(
        f"INSERT INTO update_states (robot_id, {', '.join(UPDATE_COLUMNS)}, seq, outbox, "
        f"time_utc, received_utc) VALUES (?{', ?' * len(UPDATE_COLUMNS)}, ?, ?, ?, ?) "
        "ON CONFLICT (robot_id) DO UPDATE SET "
        + ", ".join(
            f"{c} = excluded.{c}"
            for c in (*UPDATE_COLUMNS, "seq", "outbox", "time_utc", "received_utc")
        )
        + " WHERE excluded.seq > update_states.seq OR excluded.outbox IS NOT update_states.outbox",
        (robot_id, *values, seq, outbox, time_utc, now),
    )
    same = before is not None and tuple(before) == (
        body.version,
        body.state,
        body.generation,
        body.detail,
    )
    progress = (
        before is not None
        and body.state == before["state"] == "downloading"
        and (body.version, body.generation) == (before["version"], before["generation"])
    )
    if not (same or progress):  # a report resent on reconnect, or a download's progress: no
        conn.execute(
            "INSERT INTO update_history (robot_id, version, state, rollout_id, generation, "
            "detail, bytes_done, bytes_total, time_utc, received_utc) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                robot_id,
                body.version,
                body.state,
                body.rollout_id,
                body.generation,
                body.detail,
                body.bytes_done,
                body.bytes_total,
                time_utc,
                now,
            ),
        )
    if body.generation is not None:
        conn.execute(
            "UPDATE robots SET deploy_generation = MAX(deploy_generation, ?) WHERE id = ?",
            (body.generation, robot_id),
        )
    if body.rollout_id is None:
        return []
    # the row's deploy: its generation; a robot that echoes none, the version the row awaits
    cur = conn.execute(
        "UPDATE rollout_robots SET update_state = ?, update_version = ?, update_detail = ?, "
        "update_bytes_done = ?, update_bytes_total = ?, update_utc = ? "
        "WHERE rollout_id = ? AND robot_id = ? AND CASE "
        "WHEN ? IS NOT NULL AND generation IS NOT NULL THEN generation = ? "
        "ELSE ? = CASE WHEN state = 'rolling_back' THEN previous_version "
        "ELSE (SELECT version FROM rollouts WHERE id = rollout_id) END END",
        (
            body.state,
            body.version,
            body.detail,
            body.bytes_done,
            body.bytes_total,
            time_utc,
            body.rollout_id,
            robot_id,
            body.generation,
            body.generation,
            body.version,
        ),
    )
    if not cur.rowcount:
        return []
    # the rollout changed (a robot's part in it): a tab keeps the newest by this time
    conn.execute("UPDATE rollouts SET updated_utc = ? WHERE id = ?", (now, body.rollout_id))
    return [body.rollout_id]


def reports_updates(conn: sqlite3.Connection, robot_id: int) -> bool:
    """Whether the robot has ever reported an updater state (an agent with the updater)."""
    return (
        conn.execute("SELECT 1 FROM update_states WHERE robot_id = ?", (robot_id,)).fetchone()
        is not None
    )


def updater(conn: sqlite3.Connection, robot_id: int) -> RobotUpdater:
    """The robot's updater: its generation counter, latest report and recent states."""
    gen = conn.execute("SELECT deploy_generation FROM robots WHERE id = ?", (robot_id,)).fetchone()
    if gen is None:
        raise LookupError(f"robot {robot_id} not found")
    row = conn.execute(
        f"SELECT {', '.join(UPDATE_COLUMNS)}, time_utc, received_utc FROM update_states "
        "WHERE robot_id = ?",
        (robot_id,),
    ).fetchone()
    history = [
        UpdateReport(**dict(r))
        for r in conn.execute(
            "SELECT version, state, generation, detail, bytes_done, bytes_total, time_utc "
            "FROM update_history WHERE robot_id = ? ORDER BY id DESC LIMIT ?",
            (robot_id, HISTORY_SHOWN),
        )
    ]
    return RobotUpdater(
        robot_id=robot_id,
        deploy_generation=int(gen[0]),
        reports_updates=row is not None,
        latest=RobotUpdateReport(**{**dict(row), "rollback": bool(row["rollback"])})
        if row
        else None,
        history=history,
    )
