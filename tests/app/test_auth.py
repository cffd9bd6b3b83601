"""Authentication and roles: every route of the OpenAPI schema against every kind of caller."""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta

import pytest

from tests.fleet import PASSWORD, Fleet

# Who may call each route: the lowest role, or "public", "robot" (its own key only) or
# "anyone" (a person of any role or a robot). A route missing here fails the test, so a new
# route cannot ship without deciding who may call it.
EXPECTED = {
    ("get", "/api/v1/health"): "public",
    ("post", "/api/v1/auth/token"): "public",
    ("post", "/api/v1/auth/logout"): "viewer",
    ("get", "/api/v1/me"): "viewer",
    ("get", "/api/v1/users"): "admin",
    ("post", "/api/v1/users"): "admin",
    ("patch", "/api/v1/users/{user_id}"): "admin",
    ("get", "/api/v1/robots"): "viewer",
    ("post", "/api/v1/robots"): "admin",
    ("get", "/api/v1/robots/{robot_id}"): "viewer",
    ("patch", "/api/v1/robots/{robot_id}"): "admin",
    ("post", "/api/v1/robots/{robot_id}/key"): "admin",
    ("get", "/api/v1/robots/{robot_id}/telemetry"): "viewer",
    ("post", "/api/v1/robots/{robot_id}/commands"): "agronomist",
    ("post", "/api/v1/robots/{robot_id}/estop"): "agronomist",
    ("post", "/api/v1/robots/{robot_id}/runs"): "agronomist",
    ("post", "/api/v1/robots/{robot_id}/batch"): "robot",
    ("post", "/api/v1/robots/{robot_id}/camera/watch"): "viewer",
    # clips and labels (docs/server.md, "Clips and labels")
    ("post", "/api/v1/robots/{robot_id}/clips"): "robot",
    ("patch", "/api/v1/clips/{sha256}"): "robot",
    ("head", "/api/v1/clips/{sha256}"): "robot",
    ("get", "/api/v1/clips"): "viewer",
    ("get", "/api/v1/clips/{sha256}"): "viewer",
    ("get", "/api/v1/clips/{sha256}/download"): "viewer",
    ("post", "/api/v1/clips/{sha256}/frame-ticket"): "viewer",
    ("get", "/api/v1/clips/{sha256}/frames/{index}.jpg"): "viewer",
    ("put", "/api/v1/clips/{sha256}/reason"): "agronomist",
    ("post", "/api/v1/clips/{sha256}/request"): "agronomist",
    ("put", "/api/v1/clips/{sha256}/frames/{index}/label"): "agronomist",
    ("get", "/api/v1/clips/{sha256}/frames/{index}/labels"): "viewer",
    ("get", "/api/v1/labels"): "viewer",
    ("post", "/api/v1/labels/preview"): "agronomist",
    ("get", "/api/v1/robots/{robot_id}/camera-calibration"): "viewer",
    ("put", "/api/v1/robots/{robot_id}/camera-calibration"): "admin",
    ("post", "/api/v1/robots/{robot_id}/capture"): "agronomist",
    ("get", "/api/v1/robots/{robot_id}/camera/{seq}.jpg"): "viewer",
    ("get", "/api/v1/commands"): "viewer",
    ("get", "/api/v1/commands/{command_id}"): "viewer",
    ("get", "/api/v1/events"): "viewer",
    ("get", "/api/v1/fields"): "viewer",
    ("post", "/api/v1/fields"): "agronomist",
    ("get", "/api/v1/fields/{field_id}"): "viewer",
    ("get", "/api/v1/fields/{field_id}/rows"): "viewer",
    ("get", "/api/v1/runs"): "viewer",
    ("get", "/api/v1/runs/{run_id}"): "viewer",
    ("post", "/api/v1/runs/{run_id}/interventions"): "agronomist",
    ("get", "/api/v1/interventions"): "viewer",
    ("get", "/api/v1/help-requests"): "viewer",
    ("get", "/api/v1/help-requests/{request_id}"): "viewer",
    ("post", "/api/v1/help-requests/{request_id}/answer"): "agronomist",
    ("get", "/api/v1/metrics/m-per-intervention"): "viewer",
    ("get", "/api/v1/models"): "viewer",
    ("post", "/api/v1/models"): "admin",
    ("get", "/api/v1/models/{version}"): "viewer",
    ("get", "/api/v1/models/{version}/download"): "anyone",
    ("get", "/api/v1/aliases"): "viewer",
    ("put", "/api/v1/aliases/{alias}"): "admin",
    ("get", "/api/v1/aliases/{alias}/history"): "viewer",
    ("get", "/api/v1/rollouts"): "viewer",
    ("post", "/api/v1/rollouts"): "admin",
    ("get", "/api/v1/rollouts/{rollout_id}"): "viewer",
    ("post", "/api/v1/rollouts/{rollout_id}/{action}"): "admin",
    ("get", "/api/v1/robots/{robot_id}/updater"): "viewer",
    ("get", "/api/v1/audit"): "admin",
    ("get", "/api/v1/stream"): "viewer",
    ("post", "/api/v1/stream/ticket"): "viewer",
}
CALLERS = ("nobody", "robot", "viewer", "agronomist", "admin")
RANK = {"viewer": 0, "agronomist": 1, "admin": 2}


def allowed(rule: str, caller: str) -> bool:
    if rule == "public":
        return True
    if caller == "nobody":
        return False
    if rule == "anyone":
        return True
    if rule == "robot":
        return caller == "robot"
    return caller in RANK and RANK[caller] >= RANK[rule]


def _fill(path: str, fleet: Fleet) -> str:
    values = {"robot_id": str(fleet.robot_id), "alias": "stable", "action": "pause"}
    return re.sub(r"\{(\w+)\}", lambda m: values.get(m.group(1), "1"), path)


def test_every_route_is_in_the_matrix(fleet: Fleet) -> None:
    schema = fleet.client.get("/openapi.json").json()
    routes = {(m, p) for p, ops in schema["paths"].items() for m in ops}
    assert routes == set(EXPECTED), (
        f"unlisted: {sorted(routes - set(EXPECTED))}; gone: {sorted(set(EXPECTED) - routes)}"
    )


@pytest.mark.parametrize("caller", CALLERS)
def test_auth_matrix(fleet: Fleet, caller: str) -> None:
    wrong = []
    for (method, path), rule in EXPECTED.items():
        if path.endswith("/stream") and allowed(rule, caller):
            continue  # a stream that lets the caller in stays open; test_stream reads it
        if path.endswith("/logout") and allowed(rule, caller):
            continue  # it would revoke the token the rest of the matrix uses; tested below
        r = fleet.client.request(method, _fill(path, fleet), headers=fleet.auth(caller), json={})
        got_in = r.status_code not in (401, 403)
        if got_in != allowed(rule, caller):
            wrong.append(f"{method.upper()} {path} as {caller}: {r.status_code} {r.text[:120]}")
        if not allowed(rule, caller):
            assert r.status_code == (401 if caller == "nobody" else 403), wrong[-1:] or r.text
    assert not wrong, "\n".join(wrong)


def test_login_wrong_password_and_disabled_user(fleet: Fleet) -> None:
    c = fleet.client
    r = c.post("/api/v1/auth/token", data={"username": "viewer", "password": "wrong password!"})
    assert r.status_code == 401 and "wrong user name or password" in r.text
    assert c.get("/api/v1/me", headers=fleet.auth("viewer")).json()["role"] == "viewer"
    users = c.get("/api/v1/users", headers=fleet.auth("admin")).json()["items"]
    vid = next(u["id"] for u in users if u["name"] == "viewer")
    assert (
        c.patch(
            f"/api/v1/users/{vid}", json={"disabled": True}, headers=fleet.auth("admin")
        ).status_code
        == 200
    )
    assert c.get("/api/v1/me", headers=fleet.auth("viewer")).status_code == 401  # token revoked
    r = c.post("/api/v1/auth/token", data={"username": "viewer", "password": PASSWORD})
    assert r.status_code == 401
    audit = c.get("/api/v1/audit", headers=fleet.auth("admin")).json()["items"]
    assert audit[0]["action"] == "auth.failure" and audit[0]["target"] == "user:viewer"
    assert audit[1]["action"] == "user.update" and audit[1]["actor"] == "user:admin"


def test_expired_token_is_refused(fleet: Fleet) -> None:
    past = (datetime.now(UTC) - timedelta(seconds=1)).isoformat(timespec="milliseconds")
    with fleet.db.write() as conn:
        conn.execute("UPDATE tokens SET expires_utc = ?", (past,))
    r = fleet.client.get("/api/v1/me", headers=fleet.auth("admin"))
    assert r.status_code == 401 and "expired" in r.text


def test_a_robot_key_acts_only_as_its_own_robot(fleet: Fleet) -> None:
    batch = {
        "messages": [
            {
                "seq": 1,
                "time_utc": "2026-12-13T10:00:00Z",
                "body": {"kind": "status", "mode": "idle"},
            }
        ]
    }
    c = fleet.client
    own = c.post(f"/api/v1/robots/{fleet.robot_id}/batch", json=batch, headers=fleet.auth("robot"))
    assert own.status_code == 200 and own.json()["stored"] == 1
    other = c.post(
        f"/api/v1/robots/{fleet.other_robot_id}/batch", json=batch, headers=fleet.auth("robot")
    )
    assert other.status_code == 403 and "belongs to robot" in other.text
    forged = fleet.robot_key[:-4] + "AAAA"
    r = c.post(
        f"/api/v1/robots/{fleet.robot_id}/batch",
        json=batch,
        headers={"Authorization": f"Bearer {forged}"},
    )
    assert r.status_code == 401
    with fleet.db.read() as conn:
        assert conn.execute("SELECT COUNT(*) FROM received").fetchone()[0] == 1
        stored = conn.execute(
            "SELECT key_hash FROM robots WHERE id = ?", (fleet.robot_id,)
        ).fetchone()[0]
    assert fleet.robot_key not in stored  # hashed at rest


def test_rotating_a_robot_key_locks_out_the_old_one(fleet: Fleet) -> None:
    c = fleet.client
    new = c.post(f"/api/v1/robots/{fleet.robot_id}/key", headers=fleet.auth("admin")).json()["key"]
    url = "/api/v1/models/none/download"
    assert c.get(url, headers=fleet.auth("robot")).status_code == 401
    assert c.get(url, headers={"Authorization": f"Bearer {new}"}).status_code == 404


def test_docs_work_offline(fleet: Fleet) -> None:
    page = fleet.client.get("/docs")
    assert page.status_code == 200 and "/static/swagger/swagger-ui-bundle.js" in page.text
    assert "cdn" not in page.text.lower()
    js = fleet.client.get("/static/swagger/swagger-ui-bundle.js")
    assert js.status_code == 200 and len(js.content) > 100_000
