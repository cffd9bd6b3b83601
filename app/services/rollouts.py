"""Staged rollouts of a model version: canary robots first, then groups.

State lives in the database (``rollouts``, ``rollout_robots``), so a restart picks up where
it stopped; ``step`` is called whenever a robot in a rollout reports (status, command ack)
and after every operator action, and moves the rollout as far as the facts allow:

- a robot of the current stage that is ``pending`` gets a ``deploy_model`` command (with the
  robot's next generation, ``app.services.updates``) and is ``deploying``. An offline robot
  simply stays ``deploying``: it is waiting, not failed.
- a robot whose agent reports its updater's states (``UpdateStateBody``; it has sent one,
  ever) is judged by the state it reports for that deploy (before any, a refused or failed
  command ack fails it): ``committed`` → ``installed``;
  ``failed`` or ``rolled_back`` (its probation switched back) → ``failed``, with the robot's
  reason; ``cancelled`` → ``cancelled``, neither done nor a failure: the stage waits for it
  (pause and resume to send it again, or abort); any other state is still ``deploying``.
  Its status's model_version is not read: it runs the new model during probation, before it
  has committed.
- a robot that has never reported an updater state (an agent of before the updater) is judged
  by its status and command acks, as before: ``installed`` once its status reports the version
  loaded and healthy, ``failed`` when it refuses or fails the command, reports the model
  faulted, or reports another version after saying done.
- when every robot of the stage is installed or failed the next stage starts; after the last
  one the rollout is ``completed``.
- when failures exceed ``max_failures`` the rollout is ``halted``: no new deploys until an
  operator resumes (the failed and cancelled robots are then tried again) or rolls back.
- ``rollback`` sends each robot that took part its previous version (``rollback=True``, a new
  generation: a deploy of the new version still in progress on the robot is cancelled by it)
  and ends ``rolled_back`` when they all report it. Each robot is rolled back on its own: one
  whose previous version cannot be sent (no model before, or a version no longer in the
  registry) is ``rollback_impossible`` (with an event saying why) and the others go on.
"""

from __future__ import annotations

import json
import sqlite3
from typing import Any

from app.db import now_utc
from app.schemas.rollouts import Rollout, RolloutRobot, UpdateReport
from app.services import commands
from cropfollow.messages import FINAL_UPDATE_STATES, DeployModelArgs

ACTIVE = ("running", "rolling_back")
ACTIONS = {
    "pause": ({"running"}, "paused"),
    "resume": ({"paused", "halted"}, "running"),
    "abort": ({"running", "paused", "halted"}, "aborted"),
    "rollback": ({"running", "paused", "halted", "completed", "aborted"}, "rolling_back"),
}


class RolloutError(ValueError):
    """A rollout that cannot be made or an action it cannot take; the message says why."""


def deploy_args(
    conn: sqlite3.Connection, version: str, rollout_id: int | None, rollback: bool = False
) -> DeployModelArgs:
    """The arguments of a deploy of ``version``; its generation is given as it is issued
    (``commands.issue``)."""
    m = conn.execute("SELECT sha256, bytes FROM models WHERE version = ?", (version,)).fetchone()
    if m is None:
        raise RolloutError(f"model version {version!r} is not in the registry")
    return DeployModelArgs(
        version=version,
        sha256=m["sha256"],
        bytes=m["bytes"],
        url=f"/api/v1/models/{version}/download",
        rollout_id=rollout_id,
        rollback=rollback,
    )


def create(
    conn: sqlite3.Connection, version: str, stages: list[list[int]], max_failures: int, who: str
) -> int:
    if conn.execute("SELECT 1 FROM models WHERE version = ?", (version,)).fetchone() is None:
        raise RolloutError(f"model version {version!r} is not in the registry; upload it first")
    seen: set[int] = set()
    for group in stages:
        if not group:
            raise RolloutError("every stage needs at least one robot")
        for rid in group:
            if rid in seen:
                raise RolloutError(f"robot {rid} is in more than one stage")
            seen.add(rid)
            if conn.execute("SELECT 1 FROM robots WHERE id = ?", (rid,)).fetchone() is None:
                raise RolloutError(f"robot {rid} does not exist")
    busy = conn.execute(
        "SELECT rr.robot_id, r.id FROM rollout_robots rr JOIN rollouts r ON r.id = rr.rollout_id "
        f"WHERE r.state IN ('running', 'paused', 'halted', 'rolling_back') "
        f"AND rr.robot_id IN ({','.join('?' * len(seen))})",
        sorted(seen),
    ).fetchone()
    if busy is not None:
        raise RolloutError(
            f"robot {busy[0]} is already in rollout {busy[1]}; finish, abort or roll it back first"
        )
    now = now_utc()
    cur = conn.execute(
        "INSERT INTO rollouts (version, state, stage, stages, max_failures, created_by, "
        "created_utc, updated_utc) VALUES (?, 'running', 0, ?, ?, ?, ?, ?)",
        (version, len(stages), max_failures, who, now, now),
    )
    rollout_id = int(cur.lastrowid or 0)
    for k, group in enumerate(stages):
        for rid in group:
            # what it ran before this rollout: the version a rollback returns it to
            conn.execute(
                "INSERT INTO rollout_robots (rollout_id, robot_id, stage, previous_version, "
                "updated_utc) VALUES (?, ?, ?, (SELECT model_version FROM robots WHERE id = ?), ?)",
                (rollout_id, rid, k, rid, now),
            )
    return rollout_id


def get(conn: sqlite3.Connection, rollout_id: int) -> Rollout | None:
    r = conn.execute("SELECT * FROM rollouts WHERE id = ?", (rollout_id,)).fetchone()
    if r is None:
        return None
    robots = [
        _robot(x)
        for x in conn.execute(
            "SELECT rr.*, rb.name FROM rollout_robots rr JOIN robots rb ON rb.id = rr.robot_id "
            "WHERE rr.rollout_id = ? ORDER BY rr.stage, rr.robot_id",
            (rollout_id,),
        )
    ]
    return Rollout(**dict(r), robots=robots)


def _robot(x: sqlite3.Row) -> RolloutRobot:
    """A robot's row of a rollout, with its updater's latest state for the row's deploy."""
    update = (
        UpdateReport(
            version=x["update_version"],
            state=x["update_state"],
            generation=x["generation"],
            detail=x["update_detail"],
            bytes_done=x["update_bytes_done"],
            bytes_total=x["update_bytes_total"],
            time_utc=x["update_utc"],
        )
        if x["update_state"] is not None
        else None
    )
    fields = {k: x[k] for k in RolloutRobot.model_fields if k != "update"}
    return RolloutRobot(**fields, update=update)


def _send(
    conn: sqlite3.Connection, rollout_id: int, robot_id: int, args: DeployModelArgs, state: str
) -> None:
    """Issue a deploy to the robot for this rollout; the row now waits for that deploy (its
    generation), so what the robot reported of an earlier one no longer counts."""
    # a deploy still queued for the robot would only be cancelled by it on arrival
    commands.cancel_open(
        conn, robot_id, "deploy_model", f"superseded by rollout {rollout_id}'s deploy"
    )
    cmd = commands.issue(conn, robot_id, "deploy_model", args, f"rollout:{rollout_id}")
    conn.execute(
        "UPDATE robots SET target_model_version = ? WHERE id = ?", (args.version, robot_id)
    )
    _set_robot(
        conn,
        rollout_id,
        robot_id,
        state=state,
        command_id=cmd.id,
        generation=cmd.args.generation,  # type: ignore[union-attr]  # a deploy's args
        update_state=None,
        update_version=None,
        update_detail="",
        update_bytes_done=None,
        update_bytes_total=None,
        update_utc=None,
    )


def _set_robot(conn: sqlite3.Connection, rid: int, robot_id: int, **values: Any) -> None:
    values["updated_utc"] = now_utc()
    sets = ", ".join(f"{k} = ?" for k in values)
    conn.execute(
        f"UPDATE rollout_robots SET {sets} WHERE rollout_id = ? AND robot_id = ?",
        (*values.values(), rid, robot_id),
    )


def _set(conn: sqlite3.Connection, rid: int, **values: Any) -> None:
    values["updated_utc"] = now_utc()
    sets = ", ".join(f"{k} = ?" for k in values)
    conn.execute(f"UPDATE rollouts SET {sets} WHERE id = ?", (*values.values(), rid))


def _observe(conn: sqlite3.Connection, rid: int, want_of: dict[str, str], version: str) -> None:
    """Update each robot's state in the rollout from its last status and command acks."""
    rows = conn.execute(
        "SELECT rr.*, rb.model_version AS running, rb.model_healthy, rb.target_model_version, "
        "c.state AS command_state, c.detail AS command_detail, "
        "EXISTS (SELECT 1 FROM update_states u WHERE u.robot_id = rr.robot_id) AS reports "
        "FROM rollout_robots rr "
        "JOIN robots rb ON rb.id = rr.robot_id LEFT JOIN commands c ON c.id = rr.command_id "
        "WHERE rr.rollout_id = ? AND rr.state IN ('deploying', 'rolling_back')",
        (rid,),
    ).fetchall()
    for r in rows:
        want = version if r["state"] == "deploying" else r["previous_version"]
        done_state = want_of[r["state"]]
        if r["reports"]:
            _observe_updater(conn, rid, r, want, done_state)
        elif r["running"] == want and r["model_healthy"]:
            _set_robot(conn, rid, r["robot_id"], state=done_state, detail="")
        elif r["command_state"] in ("failed", "rejected"):
            _refused(conn, rid, r)
        elif r["running"] == want and not r["model_healthy"]:
            _set_robot(conn, rid, r["robot_id"], state="failed", detail="model loaded but faulted")
        elif (
            r["command_state"] == "done"
            and r["running"] != want
            and r["target_model_version"] != want
        ):
            _set_robot(
                conn,
                rid,
                r["robot_id"],
                state="failed",
                detail=f"robot reported done but runs {r['running']} (its updater rolled back)",
            )


def _refused(conn: sqlite3.Connection, rid: int, r: sqlite3.Row) -> None:
    """The robot refused or failed the deploy command itself: the row fails with its reason."""
    _set_robot(
        conn,
        rid,
        r["robot_id"],
        state="failed",
        detail=f"robot {r['command_state']} the deploy: {r['command_detail']}",
    )


def _observe_updater(
    conn: sqlite3.Connection, rid: int, r: sqlite3.Row, want: str, done_state: str
) -> None:
    """A robot with an updater: the state it reported for the row's deploy decides; before
    any, a refused or failed command (the deploy never reached the updater) is a failure."""
    u, why = r["update_state"], r["update_detail"]
    if u is None and r["command_state"] in ("failed", "rejected"):
        _refused(conn, rid, r)
    elif u == "committed" and r["update_version"] == want:
        _set_robot(conn, rid, r["robot_id"], state=done_state, detail=f"committed {want}")
    elif u == "committed":  # not the version sent: the deploy did not happen as asked
        _set_robot(
            conn,
            rid,
            r["robot_id"],
            state="failed",
            detail=f"committed {r['update_version']}, not {want}",
        )
    elif u in ("failed", "rolled_back"):
        _set_robot(conn, rid, r["robot_id"], state="failed", detail=f"{u.replace('_', ' ')}: {why}")
    elif u == "cancelled":
        _set_robot(
            conn,
            rid,
            r["robot_id"],
            state="cancelled",
            detail=f"cancelled by the robot: {why}; pause and resume to send it again, or abort",
        )


def step(conn: sqlite3.Connection, rollout_id: int) -> list[int]:
    """Advance the rollout as far as the facts allow; returns robots with new commands."""
    r = conn.execute("SELECT * FROM rollouts WHERE id = ?", (rollout_id,)).fetchone()
    if r is None or r["state"] not in ACTIVE:
        return []
    version, woken = r["version"], []
    _observe(conn, rollout_id, {"deploying": "installed", "rolling_back": "rolled_back"}, version)
    if r["state"] == "rolling_back":
        left = conn.execute(
            "SELECT COUNT(*) FROM rollout_robots WHERE rollout_id = ? AND state = 'rolling_back'",
            (rollout_id,),
        ).fetchone()[0]
        if left == 0:
            stuck = [
                str(n)
                for (n,) in conn.execute(
                    "SELECT rb.name FROM rollout_robots rr JOIN robots rb ON rb.id = rr.robot_id "
                    "WHERE rr.rollout_id = ? AND rr.state = 'rollback_impossible' "
                    "ORDER BY rb.name",
                    (rollout_id,),
                )
            ]
            detail = (
                f"rolled back, but {len(stuck)} robot(s) could not be: {', '.join(stuck)} "
                "(see each robot's detail)"
                if stuck
                else "every robot runs its previous version"
            )
            _set(conn, rollout_id, state="rolled_back", detail=detail)
        return []
    failures = conn.execute(
        "SELECT COUNT(*) FROM rollout_robots WHERE rollout_id = ? AND state = 'failed'",
        (rollout_id,),
    ).fetchone()[0]
    if failures > r["max_failures"]:
        _set(
            conn,
            rollout_id,
            state="halted",
            detail=f"{failures} robot(s) failed, more than the {r['max_failures']} allowed",
        )
        return []
    stage = r["stage"]
    while stage < r["stages"]:
        robots = conn.execute(
            "SELECT rr.robot_id, rr.state, rb.model_version, rb.model_healthy FROM rollout_robots rr "
            "JOIN robots rb ON rb.id = rr.robot_id WHERE rr.rollout_id = ? AND rr.stage = ?",
            (rollout_id, stage),
        ).fetchall()
        for x in robots:
            if x["state"] != "pending":
                continue
            if x["model_version"] == version and x["model_healthy"]:
                _set_robot(
                    conn,
                    rollout_id,
                    x["robot_id"],
                    state="installed",
                    detail="already ran this version",
                )
                continue
            _send(
                conn, rollout_id, x["robot_id"], deploy_args(conn, version, rollout_id), "deploying"
            )
            woken.append(x["robot_id"])
        states = {
            s
            for (s,) in conn.execute(
                "SELECT state FROM rollout_robots WHERE rollout_id = ? AND stage = ?",
                (rollout_id, stage),
            )
        }
        # A stage with failures within the threshold still advances once the rest installed;
        # a cancelled robot holds it (it neither has the version nor failed).
        if states <= {"installed", "failed"}:
            stage += 1
            _set(conn, rollout_id, stage=stage)
            continue
        break
    if stage >= r["stages"]:
        failed = conn.execute(
            "SELECT COUNT(*) FROM rollout_robots WHERE rollout_id = ? AND state = 'failed'",
            (rollout_id,),
        ).fetchone()[0]
        _set(
            conn,
            rollout_id,
            state="completed",
            detail="every stage installed"
            + (
                f" ({failed} robot(s) failed, within the {r['max_failures']} allowed)"
                if failed
                else ""
            ),
        )
    return woken


def act(conn: sqlite3.Connection, rollout_id: int, action: str) -> list[int]:
    """pause, resume, abort or rollback; returns robots with new commands."""
    r = conn.execute("SELECT * FROM rollouts WHERE id = ?", (rollout_id,)).fetchone()
    if r is None:
        raise RolloutError(f"rollout {rollout_id} not found")
    allowed, new_state = ACTIONS[action]
    if r["state"] not in allowed:
        raise RolloutError(
            f"cannot {action} a rollout that is {r['state']} (only one that is "
            f"{' or '.join(sorted(allowed))})"
        )
    _set(conn, rollout_id, state=new_state, detail=f"{action} by an operator")
    woken: list[int] = []
    if action == "resume":
        conn.execute(
            "UPDATE rollout_robots SET state = 'pending', detail = 'retried after resume' "
            "WHERE rollout_id = ? AND state IN ('failed', 'cancelled')",
            (rollout_id,),
        )
    if action in ("abort", "rollback"):
        for (rid,) in conn.execute(
            "SELECT robot_id FROM rollout_robots WHERE rollout_id = ?", (rollout_id,)
        ).fetchall():
            commands.cancel_open(conn, rid, "deploy_model", f"rollout {rollout_id} {action}")
    if action == "rollback":
        rows = conn.execute(
            "SELECT rr.robot_id, rr.state, rr.previous_version, rr.update_state, "
            "rb.model_version, c.state AS command_state FROM rollout_robots rr "
            "JOIN robots rb ON rb.id = rr.robot_id LEFT JOIN commands c ON c.id = rr.command_id "
            "WHERE rr.rollout_id = ?",
            (rollout_id,),
        ).fetchall()
        for x in rows:
            # a deploy the robot has (delivered) and has not finished may still activate the
            # new version: it gets the rollback too, whose newer generation cancels it
            # (its queued deploys were cancelled above: one sent, or reported on, has gone)
            in_flight = (
                x["state"] == "deploying"
                and (x["update_state"] is not None or x["command_state"] in ("sent", "received"))
                and x["update_state"] not in FINAL_UPDATE_STATES
            )
            # an installed robot is sent it whatever its status says: an updater's commit
            # may come before the status that shows the new version
            if x["state"] == "pending" or (
                x["state"] != "installed"
                and x["model_version"] == x["previous_version"]
                and not in_flight
            ):
                _set_robot(
                    conn,
                    rollout_id,
                    x["robot_id"],
                    state="rolled_back",
                    detail="never ran the new version",
                )
                continue
            if x["previous_version"] is None:
                _cannot_roll_back(
                    conn, rollout_id, x["robot_id"], "the robot had no model before this rollout"
                )
                continue
            try:
                args = deploy_args(conn, x["previous_version"], rollout_id, rollback=True)
            except RolloutError as exc:  # this robot alone cannot go back; the rest still do
                _cannot_roll_back(
                    conn,
                    rollout_id,
                    x["robot_id"],
                    f"cannot roll back: {exc}; it keeps running {x['model_version']!r}",
                )
                continue
            _send(conn, rollout_id, x["robot_id"], args, "rolling_back")
            woken.append(x["robot_id"])
    return woken + step(conn, rollout_id)


def _cannot_roll_back(conn: sqlite3.Connection, rollout_id: int, robot_id: int, why: str) -> None:
    """Mark one robot ``rollback_impossible`` and say so in its events (the answer and the
    audit name it too); the rollback goes on with the others."""
    _set_robot(conn, rollout_id, robot_id, state="rollback_impossible", detail=why)
    conn.execute(
        "INSERT INTO events (robot_id, time_utc, level, name, detail) "
        "VALUES (?, ?, 'warning', 'rollback_impossible', ?)",
        (robot_id, now_utc(), json.dumps({"rollout_id": rollout_id, "reason": why})),
    )


def step_for_robot(conn: sqlite3.Connection, robot_id: int) -> tuple[list[int], list[int]]:
    """Step every active rollout the robot takes part in; returns (robots with new commands,
    the rollouts stepped)."""
    woken: list[int] = []
    stepped = [
        rid
        for (rid,) in conn.execute(
            "SELECT r.id FROM rollouts r JOIN rollout_robots rr ON rr.rollout_id = r.id "
            "WHERE rr.robot_id = ? AND r.state IN ('running', 'rolling_back')",
            (robot_id,),
        ).fetchall()
    ]
    for rid in stepped:
        woken += step(conn, rid)
    return woken, stepped
