"""The rollout screen shows each robot's model updater live: a robot reports its updater's
states through the backlog endpoint (as its outbox would) and the open screen follows the
stream: a download's progress in %, then a rollback's reason verbatim, that row in red."""

from __future__ import annotations

import uuid

import pytest
from playwright.sync_api import expect

from tests.frontend.conftest import LiveFleet
from tests.frontend.test_ops_screens import FakeRobot, _upload

pytestmark = pytest.mark.browser

REASON = "probation: rejection rate 0.31 over 40 m, more than the 0.10 allowed"


def _deploy(fleet: LiveFleet, robot: FakeRobot) -> dict:
    (cmd,) = [
        c
        for c in fleet.api("admin", "GET", f"/commands?robot_id={robot.id}&state=queued")["items"]
        if c["name"] == "deploy_model"
    ]
    return cmd


def test_a_robots_download_then_its_rollback_show_live(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    old = _upload(live_fleet, f"9.{uuid.uuid4().int % 1000}.0")
    new = _upload(live_fleet, f"9.{uuid.uuid4().int % 1000}.1")
    robot = FakeRobot(live_fleet, "ota")
    robot.send({"kind": "status", "mode": "idle", "model_version": old})
    rollout = live_fleet.api(
        "admin", "POST", "/rollouts", {"version": new, "stages": [[robot.id]], "max_failures": 0}
    )
    cmd = _deploy(live_fleet, robot)
    args = cmd["args"]
    assert args["generation"] >= 1 and args["rollback"] is False

    def report(state: str, **extra: object) -> None:
        robot.send(
            {
                "kind": "update_state",
                "version": new,
                "rollout_id": rollout["id"],
                "generation": args["generation"],
                "command_id": cmd["id"],
                "previous_version": old,
                "state": state,
                **extra,
            }
        )

    page.login("viewer", f"/models?rollout={rollout['id']}")
    row = page.locator(f"[data-testid=rollout-robot-{robot.name}]")
    expect(row).to_be_visible()
    expect(row.locator("[data-testid=update-state]")).to_have_count(0)  # nothing reported
    # the screen is open: what follows reaches it by the stream alone
    report("offered")
    expect(row.locator("[data-testid=update-state]")).to_have_text("offered")
    report("deferred", detail="a run is active: the deploy waits for it to end")
    expect(row.locator("[data-testid=update-state]")).to_have_text(
        "deferred: a run is active: the deploy waits for it to end"
    )
    report("downloading", bytes_done=400, bytes_total=1000)
    expect(row.locator("[data-testid=update-state]")).to_have_text("downloading 40 %")
    expect(row.get_by_role("progressbar")).to_have_attribute("aria-valuenow", "40")
    page.shot("rollout-downloading", full_page=True)
    for state in ("verifying", "staged", "self_test", "shadow", "activating", "probation"):
        report(state)
    expect(row.locator("[data-testid=update-state]")).to_have_text("probation")
    report("rolled_back", detail=REASON)
    bad = row.locator("[data-testid=update-bad]")
    expect(bad).to_have_text(f"rolled back: {REASON}")
    expect(row).to_have_attribute("data-update", "rolled_back")
    # a rollback is a failure: one is more than the 0 tolerated, so the rollout halts
    expect(page.locator("[data-testid=rollout-state]")).to_have_text("halted")
    # high contrast: white on the app's red, heavy type
    colour, background, weight = bad.evaluate(
        "e => { const s = getComputedStyle(e); return [s.color, s.backgroundColor, s.fontWeight] }"
    )
    assert colour == "rgb(255, 255, 255)" and background == "rgb(176, 0, 0)", (colour, background)
    assert int(weight) >= 700
    page.shot("rollout-rolled-back", full_page=True)
    (stored,) = live_fleet.rows_of(
        "SELECT state, detail, generation FROM update_states WHERE robot_id = ?", robot.id
    )
    assert stored == {"state": "rolled_back", "detail": REASON, "generation": args["generation"]}
