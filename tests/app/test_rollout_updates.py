"""Rollouts read the robot's updater states (UpdateStateBody): stored and published on
ingest, committed installs, failed and rolled_back count towards halting, cancelled does
not, every deploy carries a higher generation than the last, and a rollback says so."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.db import migrate
from app.services.updates import UPDATE_COLUMNS
from cropfollow.messages import UpdateStateBody
from tests.app.test_rollouts import OCTET, Robot
from tests.fleet import Fleet, package_bytes


def _upload(fleet: Fleet, *versions: str) -> None:
    for v in versions:
        r = fleet.client.post(
            "/api/v1/models",
            content=package_bytes(fleet.signing_key, v),
            headers={**fleet.auth("admin"), **OCTET},
        )
        assert r.status_code == 201, r.text


def _rollout(fleet: Fleet, version: str, stages: list[list[int]], max_failures: int = 0) -> int:
    r = fleet.client.post(
        "/api/v1/rollouts",
        headers=fleet.auth("admin"),
        json={"version": version, "stages": stages, "max_failures": max_failures},
    )
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _show(fleet: Fleet, rid: int) -> dict[str, Any]:
    r = fleet.client.get(f"/api/v1/rollouts/{rid}", headers=fleet.auth("viewer"))
    assert r.status_code == 200, r.text
    return r.json()


def _states(fleet: Fleet, rid: int) -> tuple[str, dict[str, str]]:
    shown = _show(fleet, rid)
    return shown["state"], {x["name"]: x["state"] for x in shown["robots"]}


def _update(robot: Robot, c: TestClient, cmd: dict, state: str, **extra: Any) -> None:
    """The robot's updater reports STATE for the deploy CMD, echoing what it was sent."""
    args = cmd["args"]
    robot.send(
        c,
        {
            "kind": "update_state",
            "version": args["version"],
            "rollout_id": args["rollout_id"],
            "generation": args["generation"],
            "command_id": cmd["id"],
            "state": state,
            **extra,
        },
    )


def _two_robots(fleet: Fleet) -> tuple[Robot, Robot]:
    r1 = Robot(fleet, fleet.robot_id, fleet.robot_key)
    r2 = Robot(fleet, fleet.other_robot_id, fleet.other_robot_key)
    r1.runs(fleet.client, "v1")
    r2.runs(fleet.client, "v1")
    return r1, r2


def test_update_states_are_stored_published_and_shown(fleet: Fleet, monkeypatch) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    _upload(fleet, "v1", "v2")
    r1, _ = _two_robots(fleet)
    rid = _rollout(fleet, "v2", [[r1.id]])
    cmd = r1.deploy_command(c, admin)
    published: list[tuple[str, Any]] = []
    broker = c.app.state.broker  # type: ignore[attr-defined]
    monkeypatch.setattr(broker, "publish", lambda topic, event: published.append((topic, event)))
    _update(r1, c, cmd, "offered", previous_version="v1")
    _update(r1, c, cmd, "downloading", bytes_done=400, bytes_total=1000, previous_version="v1")
    _update(r1, c, cmd, "downloading", bytes_done=800, bytes_total=1000, previous_version="v1")
    # the tablet's rollout shows each report, live: the robot's row carries it
    shown = [e.robots[0].update for t, e in published if t == "rollouts"]
    assert [(u.state, u.bytes_done) for u in shown] == [
        ("offered", None),
        ("downloading", 400),
        ("downloading", 800),
    ]
    with fleet.db.read() as conn:  # the robot's latest, one row
        row = conn.execute(
            "SELECT version, state, rollout_id, generation, bytes_done, bytes_total, "
            "previous_version, command_id FROM update_states WHERE robot_id = ?",
            (r1.id,),
        ).fetchall()
    assert [tuple(x) for x in row] == [
        ("v2", "downloading", rid, cmd["args"]["generation"], 800, 1000, "v1", cmd["id"])
    ]
    robot = _show(fleet, rid)["robots"][0]
    assert robot["generation"] == cmd["args"]["generation"]
    assert robot["update"]["state"] == "downloading"
    assert (robot["update"]["bytes_done"], robot["update"]["bytes_total"]) == (800, 1000)
    assert robot["state"] == "deploying"  # in progress, not yet done
    # the robot's own updater: latest and the states it reached (progress is not a new one)
    u = c.get(f"/api/v1/robots/{r1.id}/updater", headers=fleet.auth("viewer")).json()
    assert u["reports_updates"] is True
    assert u["deploy_generation"] == cmd["args"]["generation"]
    assert u["latest"]["state"] == "downloading" and u["latest"]["previous_version"] == "v1"
    assert u["latest"]["command_id"] == cmd["id"] and u["latest"]["rollout_id"] == rid
    assert [h["state"] for h in u["history"]] == ["downloading", "offered"]
    assert c.get("/api/v1/robots/999/updater", headers=admin).status_code == 404
    assert c.get(f"/api/v1/robots/{r1.id}/updater").status_code == 401
    # a resent report (reconnect) is stored once more as the latest but is no new state
    _update(r1, c, cmd, "downloading", bytes_done=800, bytes_total=1000, previous_version="v1")
    u = c.get(f"/api/v1/robots/{r1.id}/updater", headers=admin).json()
    assert len(u["history"]) == 2


def test_committed_advances_the_stage_not_the_status_alone(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    _upload(fleet, "v1", "v2")
    r1, r2 = _two_robots(fleet)
    rid = _rollout(fleet, "v2", [[r1.id], [r2.id]])
    cmd = r1.deploy_command(c, admin)
    for state in ("offered", "downloading", "verifying", "staged", "self_test", "shadow"):
        _update(r1, c, cmd, state)
    _update(r1, c, cmd, "activating")
    _update(r1, c, cmd, "probation")
    r1.runs(c, "v2")  # on probation it runs v2: for a robot with an updater that is not done
    assert _states(fleet, rid) == ("running", {"r1": "deploying", "r2": "pending"})
    _update(r1, c, cmd, "committed")
    assert _states(fleet, rid) == ("running", {"r1": "installed", "r2": "deploying"})
    # the next stage's deploy carries r2's own next generation
    cmd2 = r2.deploy_command(c, admin)
    assert cmd2["args"]["generation"] == 1 and cmd2["args"]["rollback"] is False
    _update(r2, c, cmd2, "committed")
    state, robots = _states(fleet, rid)
    assert (state, robots) == ("completed", {"r1": "installed", "r2": "installed"})


def test_rolled_back_and_failed_count_towards_halting_cancelled_does_not(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    _upload(fleet, "v1", "v2")
    r1, r2 = _two_robots(fleet)
    rid = _rollout(fleet, "v2", [[r1.id, r2.id]], max_failures=1)
    cmd1, cmd2 = r1.deploy_command(c, admin), r2.deploy_command(c, admin)
    _update(r1, c, cmd1, "cancelled", detail="the operator cancelled it on the robot")
    shown = _show(fleet, rid)
    assert shown["state"] == "running"  # a cancel is no failure
    (x1,) = [x for x in shown["robots"] if x["name"] == "r1"]
    assert x1["state"] == "cancelled" and "the operator cancelled it" in x1["detail"]
    reason = "probation: rejection rate 0.31 over 40 m, more than the 0.10 allowed"
    _update(r2, c, cmd2, "rolled_back", detail=reason)
    shown = _show(fleet, rid)
    assert shown["state"] == "running"  # one failure: the 1 tolerated; r1 holds the stage
    (x2,) = [x for x in shown["robots"] if x["name"] == "r2"]
    assert x2["state"] == "failed" and x2["detail"] == f"rolled back: {reason}"
    assert x2["update"]["state"] == "rolled_back" and x2["update"]["detail"] == reason
    # pause, resume: the cancelled (and failed) robots are sent it again, newer generations
    assert c.post(f"/api/v1/rollouts/{rid}/pause", headers=admin).status_code == 200
    assert c.post(f"/api/v1/rollouts/{rid}/resume", headers=admin).status_code == 200
    again1, again2 = r1.deploy_command(c, admin), r2.deploy_command(c, admin)
    assert again1["args"]["generation"] > cmd1["args"]["generation"]
    assert again2["args"]["generation"] > cmd2["args"]["generation"]
    assert _states(fleet, rid) == ("running", {"r1": "deploying", "r2": "deploying"})
    # a late report of the older deploy is not about the row's deploy: it changes nothing
    _update(r1, c, cmd1, "failed", detail="old news")
    assert _states(fleet, rid)[1]["r1"] == "deploying"
    _update(r1, c, again1, "failed", detail="verify: signature by an untrusted key")
    assert _states(fleet, rid) == ("running", {"r1": "failed", "r2": "deploying"})
    _update(r2, c, again2, "failed", detail="disk full while staging")
    state, _ = _states(fleet, rid)
    assert state == "halted"  # two failures, more than the one allowed
    assert "2 robot(s) failed" in _show(fleet, rid)["detail"]


def test_a_newer_rollout_for_the_robot_gets_a_higher_generation(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    _upload(fleet, "v1", "v2", "v3")
    r1, _ = _two_robots(fleet)
    first = _rollout(fleet, "v2", [[r1.id]])
    old = r1.deploy_command(c, admin)
    _update(r1, c, old, "downloading", bytes_done=10, bytes_total=100)
    assert c.post(f"/api/v1/rollouts/{first}/abort", headers=admin).status_code == 200
    # r1's v2 deploy is still in progress on the robot when the v3 rollout starts
    second = _rollout(fleet, "v3", [[r1.id]])
    new = r1.deploy_command(c, admin)
    assert new["args"]["rollout_id"] == second
    assert new["args"]["generation"] > old["args"]["generation"]
    # the robot cancels the older one (its own rule); that report is no part of the new rollout
    _update(r1, c, old, "cancelled", detail=f"superseded by generation {new['args']['generation']}")
    assert _states(fleet, second) == ("running", {"r1": "deploying"})
    # a deploy by hand gets the next one too
    r = c.post(
        f"/api/v1/robots/{r1.id}/commands",
        headers=admin,
        json={"name": "deploy_model", "version": "v1"},
    )
    assert r.status_code == 201, r.text
    assert r.json()["args"]["generation"] == new["args"]["generation"] + 1
    # a database behind the robot (restored from a backup): its report raises the counter
    _update(r1, c, {**new, "args": {**new["args"], "generation": 40}}, "offered")
    u = c.get(f"/api/v1/robots/{r1.id}/updater", headers=admin).json()
    assert u["deploy_generation"] == 40


def test_rollback_sends_rollback_deploys_even_to_a_deploy_in_flight(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    _upload(fleet, "v1", "v2")
    r1, r2 = _two_robots(fleet)
    rid = _rollout(fleet, "v2", [[r1.id, r2.id]])
    cmd1, cmd2 = r1.deploy_command(c, admin), r2.deploy_command(c, admin)
    _update(r1, c, cmd1, "committed")  # its status still says v1: it has not sent one since
    # r2 still runs v1 but is verifying v2: left alone it could activate v2 after the rollback
    _update(r2, c, cmd2, "verifying")
    r = c.post(f"/api/v1/rollouts/{rid}/rollback", headers=admin)
    assert r.status_code == 200, r.text
    assert _states(fleet, rid) == ("rolling_back", {"r1": "rolling_back", "r2": "rolling_back"})
    back1, back2 = r1.deploy_command(c, admin), r2.deploy_command(c, admin)
    for back, before in ((back1, cmd1), (back2, cmd2)):
        assert back["args"]["version"] == "v1" and back["args"]["rollback"] is True
        assert back["args"]["generation"] > before["args"]["generation"]
    r1.runs(c, "v1")  # its status alone does not finish a robot with an updater
    assert _states(fleet, rid)[1]["r1"] == "rolling_back"
    _update(r1, c, back1, "committed")
    _update(r2, c, back2, "committed")
    assert _states(fleet, rid) == ("rolled_back", {"r1": "rolled_back", "r2": "rolled_back"})


def test_a_deploy_the_updater_never_took_fails_on_the_robots_refusal(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    _upload(fleet, "v1", "v2", "v3")
    r1, _ = _two_robots(fleet)
    first = _rollout(fleet, "v2", [[r1.id]])
    _update(r1, c, r1.deploy_command(c, admin), "committed")  # r1 has an updater
    assert _states(fleet, first)[0] == "completed"
    second = _rollout(fleet, "v3", [[r1.id]])
    cmd = r1.deploy_command(c, admin)
    r1.send(
        c,
        {"kind": "command_ack", "command_id": cmd["id"], "state": "rejected", "detail": "no disk"},
    )
    shown = _show(fleet, second)
    assert shown["state"] == "halted"
    assert shown["robots"][0]["detail"] == "robot rejected the deploy: no disk"


def test_a_robot_without_an_updater_is_still_judged_by_its_status(fleet: Fleet) -> None:
    """An agent of before the updater sends no update states: its status decides."""
    c = fleet.client
    _upload(fleet, "v1", "v2")
    r1, _ = _two_robots(fleet)
    rid = _rollout(fleet, "v2", [[r1.id]])
    r1.runs(c, "v2")
    assert _states(fleet, rid) == ("completed", {"r1": "installed"})


def test_update_states_has_a_column_for_each_wire_field(tmp_path: Path) -> None:
    db = tmp_path / "fresh.db"
    migrate(db)
    conn = sqlite3.connect(db)
    columns = {row[1] for row in conn.execute("PRAGMA table_info(update_states)")}
    wire = {n for n in UpdateStateBody.model_fields if n != "kind"}
    assert set(UPDATE_COLUMNS) == wire and not wire - columns, sorted(wire - columns)
