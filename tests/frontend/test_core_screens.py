"""The tablet app's core screens in a real browser against the live fleet: log in and out,
a session that ends, starting a row and watching it move, the e-stop reaching a robot (and
saying so when the robot's link is down), a viewer's controls disabled with the reason, and
screenshots at tablet and phone sizes. Every test also fails on a console error or a
request to another origin (the fixture's checks)."""

from __future__ import annotations

import re
import uuid
from datetime import UTC, datetime
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest
from playwright.sync_api import expect

from tests.frontend.conftest import ApiError
from tests.waiting import until

pytestmark = pytest.mark.browser
LOGIN_S = 30.0  # a password check queues for the one hashing slot on a busy 2-core machine
ESTOP_DONE_S = 20.0  # tap → "done" on a loaded 2-core machine (the target, 250 ms, is bench ui's)


def _distance(card: Any) -> float:
    text = card.get_by_test_id("robot-distance").inner_text()
    m = re.match(r"\s*([\d.]+) m", text)
    return float(m[1]) if m else -1.0


def test_wrong_password_then_log_in_and_out(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    page.allow_console_error(r"Failed to load resource: .* 401")  # the refused login
    page.open("/login")
    page.get_by_label("User name").fill("agronomist")
    page.get_by_label("Password").fill("not the password")
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_test_id("login-error")).to_have_text(
        "Wrong user name or password.", timeout=LOGIN_S * 1000
    )
    assert urlsplit(page.url).path == "/login"
    page.shot("login-refused")

    page.login("agronomist")
    for name in ("sim-1", "sim-2", "offline-3"):  # other tests may add robots of their own
        expect(page.get_by_test_id("robot-card").filter(has_text=name)).to_be_visible()
    expect(page.locator(".topbar .user")).to_contain_text("agronomist")
    token = page.evaluate("JSON.parse(sessionStorage.getItem('cropfollow.session')).token")
    page.get_by_test_id("logout").click()
    page.wait_for_url(re.compile(r"/login"))
    assert page.evaluate("sessionStorage.getItem('cropfollow.session')") is None
    # the server revoked the token, not just this tab forgetting it
    r = httpx.get(f"{live_fleet.url}/api/v1/me", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 401
    page.open("/start")  # logged out: any screen sends the person to log in
    page.wait_for_url(re.compile(r"/login\?next=%2Fstart"))


def test_an_ended_session_comes_back_to_the_same_page(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    page.allow_console_error(r"Failed to load resource: .* 401")
    robot = live_fleet.robot_ids[0]
    page.login("viewer", f"/robots/{robot}")
    expect(page.get_by_test_id("telemetry")).to_be_visible()
    # the token ends (expired or revoked) while the page is open: sign it out server-side
    token = page.evaluate("JSON.parse(sessionStorage.getItem('cropfollow.session')).token")
    httpx.post(f"{live_fleet.url}/api/v1/auth/logout", headers={"Authorization": f"Bearer {token}"})
    page.wait_for_url(re.compile(r"/login\?"), timeout=15_000)  # the stream's "closed" or a 401
    query = parse_qs(urlsplit(page.url).query)
    assert query["next"] == [f"/robots/{robot}"]
    expect(page.get_by_test_id("login-reason")).to_be_visible()
    account = live_fleet.accounts["viewer"]
    page.get_by_label("User name").fill(account.name)
    page.get_by_label("Password").fill(account.password)
    page.get_by_role("button", name="Log in").click()
    page.wait_for_url(re.compile(rf"/robots/{robot}$"))
    expect(page.get_by_test_id("telemetry")).to_be_visible()


def test_start_a_row_and_see_its_progress_move(page, phone_page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    robot = live_fleet.robot_ids[0]
    name = live_fleet.robot(robot)["name"]
    live_fleet.make_idle(robot)
    page.login("agronomist", f"/start?robot={robot}")
    page.locator("#row-select").select_option("5")
    page.get_by_test_id("robot-choice").filter(has_text=name).click()
    page.get_by_text("0.8 m/s").click()
    page.get_by_text("Early season").click()
    # the robots that cannot take the run are shown, with the reason
    expect(page.get_by_test_id("robot-choice").filter(has_text="offline-3")).to_contain_text(
        "offline"
    )
    expect(page.get_by_test_id("preflight")).to_contain_text("healthy")
    page.shot("start-preflight")
    page.get_by_test_id("start-run").click()
    page.wait_for_url(f"{live_fleet.url}/")
    card = page.locator(f"[data-testid=robot-card][data-robot='{robot}']")
    expect(card.get_by_test_id("robot-run")).to_contain_text("row 5")  # at once
    (run,) = live_fleet.rows_of(
        "SELECT id, row, speed_mps, started_by FROM runs WHERE robot_id = ? AND ended_utc IS NULL",
        robot,
    )
    assert (run["row"], run["speed_mps"], run["started_by"]) == ("5", 0.8, "user:agronomist")
    first = until(lambda: (d := _distance(card)) > 0 and d, timeout_s=30, what="metres done")
    until(lambda: _distance(card) > first + 0.5, timeout_s=30, what="the metres to move on")
    expect(card.get_by_test_id("robot-state")).to_have_text("running")
    page.shot("fleet-running")

    phone_page.login("agronomist")
    expect(phone_page.get_by_test_id("robot-card").first).to_be_visible()
    phone_page.shot("fleet-phone")
    phone_page.open(f"/robots/{robot}")
    expect(phone_page.get_by_test_id("run-panel")).to_contain_text("row 5")
    phone_page.shot("robot-phone")
    # the robot screen on the tablet: the charts fill from the stream, the camera shows frames
    page.open(f"/robots/{robot}")
    expect(page.get_by_test_id("camera-frame")).to_be_visible(timeout=20_000)
    until(
        lambda: page.get_by_test_id("camera-frame").evaluate("img => img.naturalWidth") > 0,
        timeout_s=20,
        what="a camera frame to load under the CSP",
    )
    expect(page.get_by_test_id("chart-heading").locator("canvas")).to_be_visible()
    page.shot("robot-tablet")
    live_fleet.make_idle(robot)


def test_estop_reaches_the_robot_and_shows_done(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    robot = live_fleet.robot_ids[1]
    live_fleet.make_idle(robot)
    live_fleet.start_run(robot, "2")
    page.login("agronomist", f"/robots/{robot}")
    expect(page.get_by_test_id("run-panel")).to_contain_text("row 2")
    page.get_by_test_id("estop").click()
    line = page.get_by_test_id("estop-line")
    expect(line).to_have_attribute("data-state", "done", timeout=ESTOP_DONE_S * 1000)
    (cmd,) = live_fleet.rows_of(
        "SELECT state, issued_by FROM commands WHERE robot_id = ? AND name = 'estop' "
        "ORDER BY created_utc DESC LIMIT 1",
        robot,
    )
    assert cmd == {"state": "done", "issued_by": "user:agronomist"}
    until(lambda: live_fleet.robot(robot)["estop"], timeout_s=15, what="the robot to latch")
    expect(page.get_by_test_id("estopped")).to_be_visible()
    page.shot("robot-estopped")
    # reset from the screen: the robot clears its latch
    page.get_by_test_id("reset-estop").click()
    until(lambda: not live_fleet.robot(robot)["estop"], timeout_s=15, what="the reset")
    live_fleet.make_idle(robot)


def test_estop_with_the_link_down_says_so_at_once(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    robot = live_fleet.offline_robot_id
    page.login("agronomist", f"/robots/{robot}")
    expect(page.get_by_test_id("link-down-notice")).to_be_visible()
    page.get_by_test_id("estop").click()
    expect(page.get_by_test_id("link-down")).to_contain_text("physical stop", timeout=3000)
    line = page.get_by_test_id("estop-line")
    expect(line).to_have_attribute("data-state", "sent")
    page.wait_for_timeout(1500)  # and it never claims more than the server has seen
    assert line.get_attribute("data-state") == "sent"
    assert "done" not in line.locator(".steps li.on").all_inner_texts()
    page.shot("estop-link-down")
    (cmd,) = live_fleet.rows_of(
        "SELECT state FROM commands WHERE robot_id = ? AND name = 'estop' "
        "ORDER BY created_utc DESC LIMIT 1",
        robot,
    )
    assert cmd["state"] in ("queued", "sent")  # never received: the robot is not there


def test_a_viewer_sees_the_controls_disabled_with_the_reason(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    robot = live_fleet.robot_ids[0]
    name = live_fleet.make_idle(robot)["name"]
    page.login("viewer", f"/robots/{robot}")
    estop = page.get_by_test_id("estop")
    expect(estop).to_be_disabled()
    expect(page.get_by_test_id("estop-dock")).to_contain_text(
        "agronomists and admins can send an e-stop"
    )
    for control in ("pause", "stop", "reset-estop"):
        expect(page.get_by_test_id(control)).to_be_disabled()
    expect(page.get_by_test_id("controls-reason")).to_have_text(
        "agronomists and admins can pause, resume and stop runs and reset an e-stop"
    )
    assert "agronomists and admins" in (page.get_by_test_id("stop").get_attribute("title") or "")
    page.shot("robot-viewer")
    page.open(f"/start?robot={robot}")
    page.locator("#row-select").select_option("1")
    page.get_by_test_id("robot-choice").filter(has_text=name).click()
    page.get_by_text("Early season").click()
    expect(page.get_by_test_id("start-run")).to_be_disabled()
    expect(page.get_by_test_id("step-5")).to_contain_text("agronomists and admins can start rows")
    # and the server refuses them anyway
    for path, body in (
        (f"/robots/{robot}/estop", None),
        (f"/robots/{robot}/commands", {"name": "pause"}),
    ):
        with pytest.raises(ApiError) as refused:
            live_fleet.api("viewer", "POST", path, body)
        assert refused.value.status == 403


def test_the_banner_shows_while_the_stream_is_down_and_clears(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    page.allow_console_error(r"EventSource|503")  # the browser's own lines for the refusals
    down = {"on": True}

    def stream(route: Any) -> None:
        if down["on"]:  # the Wi-Fi drops every stream the tab opens
            route.fulfill(status=503, body="the access point is rebooting")
        else:
            route.continue_()

    page.route(re.compile(r"/api/v1/stream\?"), stream)
    page.login("viewer")
    banner = page.get_by_test_id("stream-banner")
    expect(banner).to_contain_text("Reconnecting")
    expect(banner).to_contain_text(re.compile(r"last update (never|\d+ s ago)"))
    expect(page.get_by_test_id("robot-card").filter(has_text="sim-1")).to_be_visible()  # REST
    page.shot("stream-down")
    down["on"] = False
    expect(banner).to_have_count(0, timeout=20_000)  # reconnected by itself, with backoff
    card = page.locator(f"[data-testid=robot-card][data-robot='{live_fleet.robot_ids[0]}']")
    expect(card).to_contain_text(re.compile(r"last heard \d s ago"))


def test_a_robot_asking_for_help_jumps_to_the_top_until_answered(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    # a robot of this test's own that speaks through the backlog endpoint with its key: its
    # help request is exactly what the test sends; "z-" sorts it after the sim robots
    made = live_fleet.api("admin", "POST", "/robots", {"name": f"z-help-{uuid.uuid4().hex[:6]}"})
    seq = iter(range(1, 100))

    def send(body: dict[str, Any]) -> None:
        now = datetime.now(UTC).isoformat()
        r = httpx.post(
            f"{live_fleet.url}/api/v1/robots/{made['id']}/batch",
            headers={"Authorization": f"Bearer {made['key']}"},
            json={"messages": [{"seq": next(seq), "time_utc": now, "body": body}]},
            timeout=30,
        )
        assert r.status_code == 200, r.text

    def before_sim_1() -> bool:
        order = page.get_by_test_id("robot-card").evaluate_all(
            "cards => cards.map(c => Number(c.dataset.robot))"
        )
        return order.index(made["id"]) < order.index(live_fleet.robot_ids[0])

    run = live_fleet.start_run(made["id"], "9")
    send({"kind": "status", "mode": "running", "run_id": run["id"], "battery_pct": 80})
    page.login("agronomist")
    card = page.locator(f"[data-testid=robot-card][data-robot='{made['id']}']")
    expect(card).to_contain_text("running")
    assert not before_sim_1()
    reason = "a stalk is caught under the chassis"
    send({"kind": "help_request", "run_id": run["id"], "help_id": "h-1",
          "distance_along_row_m": 4.0, "cause": "stalk_contact", "reason": reason})  # fmt: skip
    send({"kind": "status", "mode": "help", "run_id": run["id"], "battery_pct": 80})
    badge = card.get_by_test_id("help-badge")
    expect(badge).to_contain_text(reason, timeout=15_000)
    until(before_sim_1, timeout_s=10, what="the card to jump to the top")
    expect(page.get_by_test_id("help-count")).to_be_visible()
    page.shot("fleet-help")
    send({"kind": "status", "mode": "running", "run_id": run["id"], "battery_pct": 80})
    expect(card.get_by_test_id("robot-state")).to_have_text("help")  # still: nobody answered
    expect(badge).to_be_visible()
    (req,) = live_fleet.api("viewer", "GET", f"/help-requests?robot_id={made['id']}")["items"]
    live_fleet.api("agronomist", "POST", f"/help-requests/{req['id']}/answer",
                   {"answer": "stop_run", "note": "pulled the stalk out"})  # fmt: skip
    expect(badge).to_have_count(0)
    until(lambda: not before_sim_1(), timeout_s=10, what="the card to go back in line")
    live_fleet.api("admin", "PATCH", f"/robots/{made['id']}", {"disabled": True})


def test_an_estop_that_could_not_be_sent_says_so_with_a_retry(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    page.allow_console_error(r"Failed to load resource: net::ERR_")  # the dropped request
    robot = live_fleet.offline_robot_id  # its e-stop is queued, harmless to the session
    page.login("agronomist", f"/robots/{robot}")
    expect(page.get_by_test_id("link-down-notice")).to_be_visible()
    before = len(live_fleet.rows_of("SELECT id FROM commands WHERE robot_id = ?", robot))
    dropped = re.compile(rf"/api/v1/robots/{robot}/estop$")
    page.route(dropped, lambda route: route.abort("connectionreset"))  # the Wi-Fi drops it
    page.get_by_test_id("estop").click()
    line = page.locator(".estop-line.not-sent")
    expect(line).to_contain_text("NOT SENT")
    expect(line).to_contain_text("physical stop")
    assert len(live_fleet.rows_of("SELECT id FROM commands WHERE robot_id = ?", robot)) == before
    page.shot("estop-not-sent")
    page.unroute(dropped)
    line.get_by_role("button", name="Retry").click()  # the person's tap, never a silent queue
    expect(page.get_by_test_id("estop-line")).to_have_attribute("data-state", "sent")
    after = live_fleet.rows_of(
        "SELECT name FROM commands WHERE robot_id = ? ORDER BY created_utc", robot
    )
    assert len(after) == before + 1 and after[-1]["name"] == "estop"


TOUCH_PX = 48  # Material Design accessibility guidelines: touch targets at least 48x48 dp
TARGETS = "button, a.btn, .topbar nav a, input:not([type=radio]), select, label.choice"


@pytest.mark.parametrize("size", ["page", "phone_page"])
def test_every_control_is_a_48_px_touch_target(size: str, request, live_fleet) -> None:  # type: ignore[no-untyped-def]
    page = request.getfixturevalue(size)
    robot = live_fleet.robot_ids[0]
    page.login("agronomist", f"/start?robot={robot}")
    page.locator("#row-select").select_option("4")
    expect(page.get_by_test_id("robot-choice").first).to_be_visible()
    for path in (None, f"/robots/{robot}", "/"):
        if path:
            page.open(path)
        expect(page.get_by_test_id("estop")).to_be_visible()
        page.wait_for_timeout(500)  # let the stream's first events render
        small = page.locator(TARGETS).evaluate_all(
            """(els, px) => els
                .filter(e => e.offsetParent !== null || getComputedStyle(e).position === 'fixed')
                .map(e => [e.outerHTML.slice(0, 80), e.getBoundingClientRect()])
                .filter(([, r]) => r.width > 0 && (r.height < px - 0.5 || r.width < px - 0.5))
                .map(([html, r]) => `${html} ${Math.round(r.width)}x${Math.round(r.height)}`)""",
            TOUCH_PX,
        )
        assert small == [], f"{path or '/start'}: smaller than {TOUCH_PX} px: {small}"
