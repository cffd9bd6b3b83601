"""Staged rollouts: canary first, advance on installed-and-healthy, wait for offline robots,
halt past the failure threshold, roll back, and survive a server restart."""

from __future__ import annotations

from fastapi.testclient import TestClient

from app.main import create_app
from tests.fleet import Fleet, package_bytes

OCTET = {"Content-Type": "application/octet-stream"}


class Robot:
    """A robot speaking through the backlog endpoint, so the test controls every message."""

    def __init__(self, fleet: Fleet, robot_id: int, key: str) -> None:
        self.fleet, self.id, self.key, self.seq = fleet, robot_id, key, 0

    def send(self, client: TestClient, *bodies: dict) -> None:
        msgs = []
        for b in bodies:
            self.seq += 1
            msgs.append({"seq": self.seq, "time_utc": "2026-12-13T10:00:00Z", "body": b})
        r = client.post(
            f"/api/v1/robots/{self.id}/batch",
            json={"messages": msgs},
            headers={"Authorization": f"Bearer {self.key}"},
        )
        assert r.status_code == 200, r.text

    def runs(self, client: TestClient, version: str, healthy: bool = True) -> None:
        self.send(
            client,
            {"kind": "status", "mode": "idle", "model_version": version, "model_healthy": healthy},
        )

    def deploy_command(self, client: TestClient, admin: dict) -> dict:
        cmds = client.get(f"/api/v1/commands?robot_id={self.id}&state=queued", headers=admin).json()
        (cmd,) = [c for c in cmds["items"] if c["name"] == "deploy_model"]
        return cmd


def _states(client: TestClient, rid: int, admin: dict) -> tuple[str, dict[str, str]]:
    r = client.get(f"/api/v1/rollouts/{rid}", headers=admin).json()
    return r["state"], {x["name"]: x["state"] for x in r["robots"]}


def test_canary_then_group_halt_rollback_and_restart(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    for v in ("v1", "v2"):
        assert (
            c.post(
                "/api/v1/models",
                content=package_bytes(fleet.signing_key, v),
                headers={**admin, **OCTET},
            ).status_code
            == 201
        )
    r1 = Robot(fleet, fleet.robot_id, fleet.robot_key)
    r2 = Robot(fleet, fleet.other_robot_id, fleet.other_robot_key)
    r1.runs(c, "v1")
    r2.runs(c, "v1")
    made = c.post(
        "/api/v1/rollouts",
        headers=admin,
        json={"version": "v2", "stages": [[r1.id], [r2.id]], "max_failures": 0},
    )
    assert made.status_code == 201, made.text
    rid = made.json()["id"]
    assert _states(c, rid, admin) == ("running", {"r1": "deploying", "r2": "pending"})
    cmd = r1.deploy_command(c, admin)
    assert cmd["args"]["version"] == "v2" and cmd["args"]["url"].endswith("/v2/download")
    # the canary installs it and reports healthy: the next stage starts
    r1.send(c, {"kind": "command_ack", "command_id": cmd["id"], "state": "done"})
    r1.runs(c, "v2")
    assert _states(c, rid, admin) == ("running", {"r1": "installed", "r2": "deploying"})
    # r2 is offline: it waits (and the server restarting changes nothing)
    fleet.client.__exit__(None, None, None)
    with TestClient(create_app(fleet.settings)) as c2:
        assert _states(c2, rid, admin) == ("running", {"r1": "installed", "r2": "deploying"})
        with c2.app.state.db.write() as conn:  # type: ignore[attr-defined]  # r2: heard long ago
            conn.execute(
                "UPDATE robots SET last_seen_utc = '2026-01-01T00:00:00.000+00:00' WHERE id = ?",
                (r2.id,),
            )
        shown = c2.get(f"/api/v1/rollouts/{rid}", headers=admin).json()["robots"]
        assert [(x["name"], x["link"], x["waiting"]) for x in shown] == [
            ("r1", "online", False),
            ("r2", "offline", True),
        ]
        robots = {x["name"]: x for x in c2.get("/api/v1/robots", headers=admin).json()["items"]}
        assert robots["r2"]["target_model_version"] == "v2"
        # r2 comes back and fails the deploy: one failure is more than the 0 allowed
        cmd2 = r2.deploy_command(c2, admin)
        r2.send(
            c2,
            {
                "kind": "command_ack",
                "command_id": cmd2["id"],
                "state": "failed",
                "detail": "smoke test: non-finite output",
            },
        )
        state, robots_state = _states(c2, rid, admin)
        assert (state, robots_state["r2"]) == ("halted", "failed")
        detail = c2.get(f"/api/v1/rollouts/{rid}", headers=admin).json()
        assert "smoke test" in detail["robots"][1]["detail"]
        r = c2.post(f"/api/v1/rollouts/{rid}/pause", headers=admin)
        assert r.status_code == 409 and "halted" in r.text
        # roll back: r1 is sent v1 again; r2 never left v1
        assert c2.post(f"/api/v1/rollouts/{rid}/rollback", headers=admin).status_code == 200
        assert _states(c2, rid, admin) == (
            "rolling_back",
            {"r1": "rolling_back", "r2": "rolled_back"},
        )
        back = r1.deploy_command(c2, admin)
        assert back["args"]["version"] == "v1"
        r1.runs(c2, "v1")
        assert _states(c2, rid, admin)[0] == "rolled_back"
        actions = [a["action"] for a in c2.get("/api/v1/audit", headers=admin).json()["items"]]
        assert {"rollout.create", "rollout.rollback", "model.upload"} <= set(actions)


def test_a_faulted_model_counts_as_failed_and_resume_retries(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    assert (
        c.post(
            "/api/v1/models",
            content=package_bytes(fleet.signing_key, "v3"),
            headers={**admin, **OCTET},
        ).status_code
        == 201
    )
    r1 = Robot(fleet, fleet.robot_id, fleet.robot_key)
    rid = c.post(
        "/api/v1/rollouts",
        headers=admin,
        json={"version": "v3", "stages": [[r1.id]], "max_failures": 0},
    ).json()["id"]
    r1.runs(c, "v3", healthy=False)
    assert _states(c, rid, admin) == ("halted", {"r1": "failed"})
    assert c.post(f"/api/v1/rollouts/{rid}/resume", headers=admin).status_code == 200
    assert _states(c, rid, admin) == ("running", {"r1": "deploying"})
    r1.runs(c, "v3", healthy=True)
    assert _states(c, rid, admin) == ("completed", {"r1": "installed"})
    r = c.post("/api/v1/rollouts", headers=admin, json={"version": "nope", "stages": [[r1.id]]})
    assert r.status_code == 422 and "not in the registry" in r.text
    r = c.post(
        "/api/v1/rollouts", headers=admin, json={"version": "v3", "stages": [[r1.id], [r1.id]]}
    )
    assert r.status_code == 422 and "more than one stage" in r.text


def test_a_robot_that_cannot_roll_back_does_not_stop_the_others(fleet: Fleet) -> None:
    """r1 ran a version the registry never had (a hand-installed model): it cannot be sent
    back, so it alone is rollback_impossible (answer, event, audit); r2 rolls back."""
    c, admin = fleet.client, fleet.auth("admin")
    for v in ("v1", "v2"):
        r = c.post(
            "/api/v1/models",
            content=package_bytes(fleet.signing_key, v),
            headers={**admin, **OCTET},
        )
        assert r.status_code == 201, r.text
    r1 = Robot(fleet, fleet.robot_id, fleet.robot_key)
    r2 = Robot(fleet, fleet.other_robot_id, fleet.other_robot_key)
    r1.runs(c, "hand-installed-0.9")
    r2.runs(c, "v1")
    rid = c.post(
        "/api/v1/rollouts", headers=admin, json={"version": "v2", "stages": [[r1.id, r2.id]]}
    ).json()["id"]
    for robot in (r1, r2):
        cmd = robot.deploy_command(c, admin)
        robot.send(c, {"kind": "command_ack", "command_id": cmd["id"], "state": "done"})
        robot.runs(c, "v2")
    assert _states(c, rid, admin) == ("completed", {"r1": "installed", "r2": "installed"})
    r = c.post(f"/api/v1/rollouts/{rid}/rollback", headers=admin)
    assert r.status_code == 200, r.text
    shown = {x["name"]: x for x in r.json()["robots"]}
    assert shown["r1"]["state"] == "rollback_impossible"
    assert "hand-installed-0.9" in shown["r1"]["detail"] and "v2" in shown["r1"]["detail"]
    assert shown["r2"]["state"] == "rolling_back"
    assert r2.deploy_command(c, admin)["args"]["version"] == "v1"
    r2.runs(c, "v1")
    done = c.get(f"/api/v1/rollouts/{rid}", headers=admin).json()
    assert done["state"] == "rolled_back" and "r1" in done["detail"]
    events = c.get(f"/api/v1/events?robot_id={r1.id}", headers=admin).json()["items"]
    assert [e["name"] for e in events] == ["rollback_impossible"]
    audit = c.get("/api/v1/audit", headers=admin).json()["items"]
    (rollback,) = [a for a in audit if a["action"] == "rollout.rollback"]
    assert f"[{r1.id}]" in rollback["detail"]
