"""The operations screens in a real browser: help requests, the interventions dashboard,
the field schematic, models and rollouts, admin. Robots made here are registered through
the API and speak through the backlog endpoint with their key (they never connect), so
their runs, interventions and help requests are exactly what each test sent."""

from __future__ import annotations

import io
import itertools
import uuid
import zipfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.fleet import package_bytes
from tests.frontend.conftest import PHONE, LiveFleet
from tests.waiting import until

pytestmark = pytest.mark.browser

SCREENS = ["/help", "/dashboard", "/models", "/admin"]
# the browser's own console line for a camera watch refused with 409: the robots made here
# never hold a link (they speak through backlog batches), so they cannot send previews
WATCH_REFUSED = r"status of 409 .*camera/watch"


class FakeRobot:
    """A robot registered through the API that sends its messages as backlog batches."""

    def __init__(self, fleet: LiveFleet, prefix: str) -> None:
        made = fleet.api("admin", "POST", "/robots", {"name": f"{prefix}-{uuid.uuid4().hex[:6]}"})
        self.fleet, self.id, self.name, self.key = fleet, made["id"], made["name"], made["key"]
        self._seq = itertools.count(1)

    def send(self, *bodies: dict[str, Any]) -> None:
        now = datetime.now(UTC).isoformat()
        r = httpx.post(
            f"{self.fleet.url}/api/v1/robots/{self.id}/batch",
            headers={"Authorization": f"Bearer {self.key}"},
            json={
                "messages": [{"seq": next(self._seq), "time_utc": now, "body": b} for b in bodies]
            },
            timeout=30,
        )
        assert r.status_code == 200, r.text

    def run(self, field_id: int, row: str) -> str:
        run = self.fleet.api(
            "agronomist", "POST", f"/robots/{self.id}/runs",
            {"field_id": field_id, "row": row, "speed_mps": 0.8, "growth_stage": "late"},
        )  # fmt: skip
        return str(run["id"])

    def end(self, run_id: str, distance_m: float, reason: str = "completed") -> None:
        self.send({"kind": "run_ended", "run_id": run_id, "distance_driven_m": distance_m,
                   "end_reason": reason})  # fmt: skip


def _go(page, role: str, path: str) -> None:  # type: ignore[no-untyped-def]
    """Log in as ROLE and land on PATH (its query kept: login URL-encodes ?next=)."""
    page.login(role, path)


def _field(fleet: LiveFleet, rows: int = 4, length_m: float = 80.0) -> dict[str, Any]:
    geo = {"type": "FeatureCollection", "coordinate_units": "m", "features": [
        {"type": "Feature", "properties": {"row": str(i + 1)},
         "geometry": {"type": "LineString", "coordinates": [[0, 0.76 * i], [length_m, 0.76 * i]]}}
        for i in range(rows)
    ]}  # fmt: skip
    return fleet.api("agronomist", "POST", "/fields", {
        "name": f"h4-{uuid.uuid4().hex[:6]}", "crop": "corn", "row_spacing_m": 0.76,
        "rows_geojson": geo})  # fmt: skip


def _intervention(fleet: LiveFleet, run_id: str, at_m: float, note: str) -> None:
    fleet.api("agronomist", "POST", f"/runs/{run_id}/interventions",
              {"distance_along_row_m": at_m, "cause": "operator", "note": note})  # fmt: skip


def test_a_help_request_appears_is_answered_and_recorded(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    field = _field(live_fleet)
    robot = FakeRobot(live_fleet, "helpbot")
    run_id = robot.run(field["id"], "2")
    reason = "touched a stalk at 12.4 m: put it back in the lane"
    robot.send({"kind": "help_request", "run_id": run_id, "help_id": "h-1",
                "distance_along_row_m": 12.4, "cause": "stalk_contact", "reason": reason})  # fmt: skip
    # this robot never links (it is heard through backlogs): its camera watch is refused
    # (409, which the browser logs) and the card says why instead of a frame
    page.allow_console_error(WATCH_REFUSED)
    _go(page, "agronomist", "/help")
    card = page.locator(f"[data-testid=help-card][data-state=open]:has-text('{robot.name}')")
    card.wait_for()
    assert card.locator("[data-testid=help-reason]").inner_text() == reason
    assert "waiting" in card.locator("[data-testid=waited]").inner_text()
    for answer in ("resume", "skip_row", "stop_run"):
        assert card.locator(f"[data-testid=answer-{answer}]").is_enabled()
    until(
        lambda: "not connected" in (t := card.inner_text()) or "link is down" in t,
        what="no camera, and why, on the card",
    )
    page.shot("help-tablet")
    card.locator("[data-testid=help-note]").fill("moved it back by hand")
    card.locator("[data-testid=answer-resume]").click()
    answered = page.locator(
        f"[data-testid=help-card][data-state=answered]:has-text('{robot.name}')"
    )
    answered.wait_for()
    assert answered.locator("[data-testid=answer-command]").get_attribute("data-state") == "queued"
    page.shot("help-answered")
    (req,) = live_fleet.rows_of("SELECT * FROM help_requests WHERE run_id = ?", run_id)
    assert (req["state"], req["answer"], req["note"]) == (
        "answered",
        "resume",
        "moved it back by hand",
    )
    (i,) = live_fleet.rows_of("SELECT * FROM interventions WHERE run_id = ?", run_id)
    assert i["note"] == "moved it back by hand" and i["initiated_by"] == "user:agronomist"
    audit = live_fleet.rows_of(
        "SELECT * FROM audit WHERE action = 'help.answer' AND target = ?", f"robot:{robot.name}"
    )
    assert len(audit) == 1 and audit[0]["actor"] == "user:agronomist"


def test_a_viewer_sees_the_answers_disabled_with_the_reason(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    field = _field(live_fleet)
    robot = FakeRobot(live_fleet, "helpview")
    run_id = robot.run(field["id"], "1")
    robot.send({"kind": "help_request", "run_id": run_id, "help_id": "h-v",
                "distance_along_row_m": 3.0, "cause": "stalk_contact", "reason": "stuck"})  # fmt: skip
    page.allow_console_error(WATCH_REFUSED)
    _go(page, "viewer", "/help")
    card = page.locator(f"[data-testid=help-card]:has-text('{robot.name}')")
    card.wait_for()
    assert card.locator("[data-testid=answer-resume]").is_disabled()
    assert "agronomists and admins can answer help requests" in card.inner_text()


def _cells(page, testid: str) -> list[list[str]]:  # type: ignore[no-untyped-def]
    return page.eval_on_selector_all(
        f"[data-testid={testid}] tbody tr",
        "rows => rows.map(r => [...r.cells].map(c => c.innerText.trim()))",
    )


def test_the_dashboards_numbers_equal_the_metrics_api(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    field = _field(live_fleet)
    robots = [FakeRobot(live_fleet, "dash"), FakeRobot(live_fleet, "dash")]
    for robot, (distance, n) in zip(robots, [(240.0, 3), (95.5, 0)], strict=True):
        run_id = robot.run(field["id"], "1")
        for k in range(n):
            _intervention(live_fleet, run_id, 10.0 * (k + 1), f"{robot.name} #{k}")
        robot.end(run_id, distance)
    _go(page, "viewer", f"/dashboard?group_by=robot&field_id={field['id']}")
    page.locator("[data-testid=forest-row]").nth(1).wait_for()
    api = live_fleet.api(
        "viewer", "GET", f"/metrics/m-per-intervention?group_by=robot&field_id={field['id']}"
    )
    shown = {row[0]: row for row in _cells(page, "groups-table")}
    assert set(shown) == {g["robot"] for g in api["groups"]} == {r.name for r in robots}
    for g in api["groups"]:
        _name, runs, dist, n, point, low, high = shown[g["robot"]]
        assert (int(runs), float(dist), int(n)) == (g["runs"], g["distance_m"], g["interventions"])
        assert float(low) == pytest.approx(g["ci95_low_m"], abs=0.05)
        if g["m_per_intervention"] is None:
            assert (point, high) == ("", "∞")
        else:
            assert float(point) == pytest.approx(g["m_per_intervention"], abs=0.05)
            assert float(high) == pytest.approx(g["ci95_high_m"], abs=0.05)
    assert len(_cells(page, "interventions-table")) == 3
    page.shot("dashboard-tablet", full_page=True)
    # drill down: a group → its runs → one run's telemetry and interventions
    page.locator(f"[data-testid=forest-row][data-key='{robots[0].name}']").click()
    page.locator("[data-testid=runs-table] tbody tr").first.wait_for()
    (run_row,) = _cells(page, "runs-table")
    assert run_row[1] == robots[0].name and run_row[7] == "3"
    page.locator("[data-testid=runs-table] tbody tr").first.click()
    page.locator("[data-testid=run-detail]").wait_for()
    until(lambda: len(_cells(page, "run-interventions")) == 3, what="the run's interventions")
    # CSV export of what is shown: the drill-down's interventions table
    with page.expect_download() as dl:
        page.locator("[data-testid=interventions-table] [data-testid=csv-export]").click()
    csv = Path(dl.value.path()).read_text(encoding="utf-8").splitlines()
    assert csv[0].startswith("Time (UTC),Robot,Cause,Run,At (m)")
    assert sorted(line.split(",")[-1] for line in csv[1:]) == [
        f"{robots[0].name} #{k}" for k in range(3)
    ]
    page.shot("dashboard-drilldown", full_page=True)


def test_a_field_schematic_shows_rows_done_and_interventions(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    field = _field(live_fleet, rows=6)
    robot = FakeRobot(live_fleet, "fieldbot")
    done = robot.run(field["id"], "2")
    _intervention(live_fleet, done, 33.0, "here")
    robot.end(done, 80.0)
    robot.run(field["id"], "4")  # on it now, never heard from
    _go(page, "viewer", f"/fields/{field['id']}")
    page.locator("[data-testid=schematic-row]").nth(5).wait_for()
    assert page.locator("[data-testid=schematic-row].done").count() == 1
    assert page.locator("[data-testid=schematic-row].done").get_attribute("data-row") == "2"
    assert page.locator("[data-testid=schematic-intervention]").count() == 1
    assert page.locator(f"[data-testid=schematic-robot][data-robot='{robot.name}']").count() == 1
    page.shot("field-tablet")


def _upload(fleet: LiveFleet, version: str, package: bytes | None = None) -> str:
    """A package of ``version`` signed with the fleet's key (or ``package``, made so),
    uploaded as the admin."""
    key = fleet.db_path.parent / "keys" / "signing.key"
    up = httpx.post(
        f"{fleet.url}/api/v1/models", content=package or package_bytes(key, version),
        headers={"Authorization": f"Bearer {fleet.tokens['admin']}",
                 "Content-Type": "application/octet-stream"},
    )  # fmt: skip
    assert up.status_code == 201, up.text
    return version


def _tampered(package: bytes) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(package)) as src, zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            body = src.read(item)
            dst.writestr(item, body + b"!" if item.filename == "model.onnx" else body)
    return out.getvalue()


def test_a_tampered_package_shows_the_servers_reason_verbatim(page, live_fleet, tmp_path) -> None:  # type: ignore[no-untyped-def]
    key = live_fleet.db_path.parent / "keys" / "signing.key"
    bad = _tampered(package_bytes(key, f"7.7.{uuid.uuid4().int % 1000}"))
    expected = httpx.post(
        f"{live_fleet.url}/api/v1/models", content=bad,
        headers={"Authorization": f"Bearer {live_fleet.tokens['admin']}",
                 "Content-Type": "application/octet-stream"},
    )  # fmt: skip
    assert expected.status_code == 422
    (tmp_path / "bad.cfpkg").write_bytes(bad)
    page.allow_console_error("Failed to load resource: .* 422")
    _go(page, "admin", "/models")
    page.locator("[data-testid=upload-file]").set_input_files(str(tmp_path / "bad.cfpkg"))
    page.locator("[data-testid=upload]").click()
    shown = page.locator("[data-testid=upload-refusal] pre").inner_text()
    assert shown == expected.json()["detail"]
    page.shot("models-refused", full_page=True)


def test_start_pause_and_roll_back_a_rollout(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    version = _upload(live_fleet, f"8.{uuid.uuid4().int % 1000}.0")
    robot = FakeRobot(live_fleet, "canary")  # never connects: it waits in the rollout
    _go(page, "admin", "/models")
    page.locator("[data-testid=rollout-version]").select_option(version)
    page.locator(f"[data-testid=stage-{robot.name}-1]").check()
    page.locator("[data-testid=rollout-start]").click()
    rollout = page.locator(f"[data-testid=rollout]:has-text('{version}')")
    until(lambda: rollout.get_attribute("data-state") == "running", what="the rollout to run")
    assert robot.name in rollout.locator("[data-testid=rollout-robots]").inner_text()
    page.shot("rollout-running", full_page=True)
    rollout.locator("[data-testid=rollout-pause]").click()
    until(lambda: rollout.get_attribute("data-state") == "paused", what="the rollout to pause")
    rollback = rollout.locator("[data-testid=rollout-rollback] button")
    rollback.click()
    assert "Tap again" in rollback.inner_text()  # a destructive action confirms
    rollback.click()
    until(
        lambda: rollout.get_attribute("data-state") in ("rolling_back", "rolled_back"),
        what="the rollout to roll back",
    )
    rid = int(rollout.locator("h3").inner_text().split(":")[0].split()[-1])
    actions = [a["action"] for a in live_fleet.rows_of(
        "SELECT action FROM audit WHERE target = ? ORDER BY id", f"rollout:{rid}")]  # fmt: skip
    assert actions == ["rollout.create", "rollout.pause", "rollout.rollback"]
    page.shot("rollout-rolled-back", full_page=True)


def test_a_package_with_a_one_row_network_says_so_in_the_registry(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    from tests.robot_agent.test_one_row_network import two_network_package

    key = live_fleet.db_path.parent / "keys" / "signing.key"
    version = f"9.{uuid.uuid4().int % 1000}.1"
    _upload(live_fleet, version, two_network_package(key, version))
    plain = _upload(live_fleet, f"9.{uuid.uuid4().int % 1000}.2")
    _go(page, "viewer", "/models")
    table = page.locator("[data-testid=models-table]")
    table.wait_for()
    row = table.locator(f"tr:has-text('{version}')")
    assert "combined fp32 + one-row network" in row.inner_text()
    assert "one-row network" not in table.locator(f"tr:has-text('{plain}')").inner_text()
    page.shot("models-one-row-network", full_page=True)


def test_a_viewer_sees_models_and_admin_controls_disabled(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    _go(page, "viewer", "/models")
    page.locator("[data-testid=models-table]").wait_for()
    assert page.locator("[data-testid=upload]").is_disabled()
    assert (
        "only admins can upload models"
        in page.locator("fieldset:has([data-testid=upload])").inner_text()
    )
    assert page.locator("[data-testid=rollout-start]").is_disabled()
    page.goto(live_fleet.url + "/admin")
    page.locator("[data-testid=register-robot]").wait_for()
    assert page.locator("[data-testid=register-robot]").is_disabled()
    assert "only admins can read the audit log" in page.locator("[data-testid=audit]").inner_text()


def test_admin_registers_a_robot_and_sees_its_key_once(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    name = f"reg-{uuid.uuid4().hex[:6]}"
    _go(page, "admin", "/admin")
    page.locator("#nr-name").fill(name)
    page.locator("[data-testid=register-robot]").click()
    key = page.locator("[data-testid=robot-key-value]").input_value()
    (robot,) = [
        r for r in live_fleet.api("admin", "GET", "/robots?limit=500")["items"] if r["name"] == name
    ]
    assert key.startswith(f"cfr_{robot['id']}_")
    # the key authenticates: a robot is refused a download it was not sent (403), not 401
    r = httpx.get(
        f"{live_fleet.url}/api/v1/models/0.0.1/download", headers={"Authorization": f"Bearer {key}"}
    )
    assert r.status_code in (403, 404), r.text
    page.locator("[data-testid=audit-action]").fill("robot.create")
    page.locator("[data-testid=audit-action]").press("Enter")
    until(
        lambda: name in page.locator("[data-testid=audit-table]").inner_text(), what="the audit row"
    )
    page.shot("admin-tablet", full_page=True)


@pytest.mark.parametrize("path", SCREENS)
def test_each_screen_at_phone_size_has_no_console_errors(phone_page, live_fleet, path) -> None:  # type: ignore[no-untyped-def]
    assert phone_page.viewport_size == PHONE
    phone_page.allow_console_error(WATCH_REFUSED)  # earlier tests' robots' help requests
    phone_page.login("admin", path)
    phone_page.locator("main.page h1").wait_for()
    phone_page.wait_for_timeout(1500)  # its requests answered, the stream open
    name = f"phone{path.replace('/', '-')}"
    phone_page.shot(name, full_page=True)  # the fixed e-stop dock lands mid-page in this one
    for i, panel in enumerate(phone_page.locator("main .panel").all()[:3]):
        panel.scroll_into_view_if_needed()
        phone_page.shot(f"{name}-{i}")  # as the phone shows it, dock at the bottom
    width = phone_page.evaluate("document.documentElement.scrollWidth")
    assert width <= PHONE["width"], f"{path} is {width} px wide on a {PHONE['width']} px phone"


def test_admin_adds_a_user_resets_their_password_and_disables_them(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    name = f"ann-{uuid.uuid4().hex[:6]}"
    _go(page, "admin", "/admin")
    page.locator("#nu-name").fill(name)
    page.locator("#nu-role").select_option("agronomist")
    page.locator("#nu-pass").fill("meadow-lantern-4471-sorghum")
    page.locator("[data-testid=add-user]").click()
    row = page.locator(f"[data-testid=user-row][data-name='{name}']")
    row.wait_for()
    row.locator("input[type=password]").fill("furrow-compass-8802-tassel")
    row.get_by_role("button", name="Reset password").click()
    until(lambda: "password reset" in row.inner_text(), what="the reset to be confirmed")
    r = httpx.post(f"{live_fleet.url}/api/v1/auth/token",
                   data={"username": name, "password": "furrow-compass-8802-tassel"})  # fmt: skip
    assert r.status_code == 200, r.text  # the new password works
    disable = row.locator("[data-testid=disable-user] button")
    disable.click()
    assert "Tap again" in disable.inner_text()  # a destructive action confirms first
    (user,) = live_fleet.rows_of("SELECT disabled FROM users WHERE name = ?", name)
    assert user["disabled"] == 0  # not yet: one tap only arms it
    disable.click()
    until(lambda: "disabled" in row.inner_text(), what="the user to show disabled")
    (user,) = live_fleet.rows_of("SELECT disabled FROM users WHERE name = ?", name)
    assert user["disabled"] == 1
    actions = [a["action"] for a in live_fleet.rows_of(
        "SELECT action FROM audit WHERE target = ? ORDER BY id", f"user:{name}")]  # fmt: skip
    assert actions == ["user.create", "user.update", "user.update"]


def test_an_admin_moves_the_canary_alias_and_sees_its_history(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    version = _upload(live_fleet, f"6.{uuid.uuid4().int % 1000}.1")
    _go(page, "admin", "/models")
    canary = page.locator("[data-testid=alias-canary]")
    canary.locator("select").select_option(version)
    canary.get_by_role("button", name="Point canary here").click()
    until(
        lambda: canary.locator("[data-testid=alias-version]").inner_text() == version,
        what="the canary alias to move",
    )
    until(lambda: f"→ {version}" in canary.locator(".history").inner_text(), what="its history")
    (alias,) = live_fleet.rows_of("SELECT version FROM aliases WHERE alias = 'canary'")
    assert alias["version"] == version
