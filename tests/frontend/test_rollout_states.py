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


class Canary:
    """A robot (backlog batches) in a rollout of its own, from one version to the next,
    that reports its updater's states for the rollout's deploy."""

    def __init__(self, fleet: LiveFleet) -> None:
        self.old = _upload(fleet, f"9.{uuid.uuid4().int % 1000}.0")
        self.new = _upload(fleet, f"9.{uuid.uuid4().int % 1000}.1")
        self.robot = FakeRobot(fleet, "ota")
        self.robot.send({"kind": "status", "mode": "idle", "model_version": self.old})
        self.rollout = fleet.api(
            "admin",
            "POST",
            "/rollouts",
            {"version": self.new, "stages": [[self.robot.id]], "max_failures": 0},
        )
        self.cmd = _deploy(fleet, self.robot)

    def report(self, state: str, **extra: object) -> None:
        self.robot.send(
            {
                "kind": "update_state",
                "version": self.new,
                "rollout_id": self.rollout["id"],
                "generation": self.cmd["args"]["generation"],
                "command_id": self.cmd["id"],
                "previous_version": self.old,
                "state": state,
                **extra,
            }
        )


def test_a_robots_download_then_its_rollback_show_live(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    canary = Canary(live_fleet)
    robot, rollout, report = canary.robot, canary.rollout, canary.report
    args = canary.cmd["args"]
    assert args["generation"] >= 1 and args["rollback"] is False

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
    # the rollout's panel alone (docs/app/rollout-rolled-back.png is one of these)
    page.locator("[data-testid=rollout]").screenshot(path=str(page.shots / "rollout-panel.png"))
    (stored,) = live_fleet.rows_of(
        "SELECT state, detail, generation FROM update_states WHERE robot_id = ?", robot.id
    )
    assert stored == {"state": "rolled_back", "detail": REASON, "generation": args["generation"]}


def test_a_rolled_back_robot_reads_on_a_phone(phone_page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    canary = Canary(live_fleet)
    canary.report("rolled_back", detail=REASON)
    phone_page.login("viewer", f"/models?rollout={canary.rollout['id']}")
    row = phone_page.locator(f"[data-testid=rollout-robot-{canary.robot.name}]")
    bad = row.locator("[data-testid=update-bad]")
    expect(bad).to_have_text(f"rolled back: {REASON}")
    bad.scroll_into_view_if_needed()
    box = bad.bounding_box()
    assert box is not None and box["x"] >= 0 and box["x"] + box["width"] <= 390, box
    phone_page.shot("rollout-rolled-back-phone")
