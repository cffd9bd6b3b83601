"""The browser fixture itself: a page on the live fleet, its origin gate and error checks."""

from __future__ import annotations

import sqlite3
from urllib.parse import urlsplit

import pytest

from tests.waiting import until

pytestmark = pytest.mark.browser


def test_the_app_loads_and_a_person_logs_in(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    page.login("viewer")
    assert urlsplit(page.url).path == "/"
    token = page.evaluate("Object.values({...sessionStorage}).join(' ')")
    assert token, "the app keeps the tab's token in sessionStorage"
    shot = page.shot("fleet")
    assert shot.stat().st_size > 1000
    robots = live_fleet.api("viewer", "GET", "/robots")["items"]
    assert {r["link"] for r in robots if r["id"] in live_fleet.robot_ids} == {"online"}


def test_a_request_to_another_origin_is_aborted_and_recorded(page) -> None:  # type: ignore[no-untyped-def]
    page.goto("about:blank")  # no CSP here: only the fixture's gate stands in the way
    page.set_content("<p>a page that reaches out</p>")
    # 198.51.100.0/24 is TEST-NET-2 (RFC 5737): never routed, so only the gate can answer
    outcome = page.evaluate(
        "fetch('http://198.51.100.7/font.woff2').then(() => 'loaded', e => e.name)"
    )
    assert outcome == "TypeError"  # the fetch failed: aborted in the browser
    assert page.foreign == ["http://198.51.100.7/font.woff2"]
    assert any("ERR_BLOCKED_BY_CLIENT" in e for e in page.errors)
    page.foreign.clear()  # seen: the teardown's check would fail this test otherwise
    page.errors.clear()


def test_console_errors_and_exceptions_are_recorded(page) -> None:  # type: ignore[no-untyped-def]
    page.goto("about:blank")
    page.evaluate("console.error('the tractor is on fire')")
    page.evaluate("setTimeout(() => { throw new Error('unhandled in a callback') }, 0)")
    page.wait_for_timeout(100)
    assert any("the tractor is on fire" in e for e in page.errors)
    assert any("unhandled in a callback" in e for e in page.errors)
    page.allow_console_error("the tractor is on fire")
    page.allow_console_error("unhandled in a callback")
    assert page.unexpected_errors() == []


def test_the_database_helper_reads_the_servers_rows(live_fleet) -> None:  # type: ignore[no-untyped-def]
    names = {r["name"] for r in live_fleet.rows_of("SELECT name FROM users")}
    assert names >= {"admin", "agronomist", "viewer"}
    with live_fleet.db() as conn, pytest.raises(sqlite3.OperationalError, match="readonly"):
        conn.execute("DELETE FROM users")


def test_make_idle_stops_a_run_and_leaves_the_robot_idle(live_fleet) -> None:  # type: ignore[no-untyped-def]
    robot = live_fleet.robot_ids[1]
    live_fleet.make_idle(robot)
    run = live_fleet.start_run(robot, "3", speed_mps=0.3)
    until(lambda: live_fleet.robot(robot)["mode"] == "running", what="the run to start")
    now = live_fleet.make_idle(robot)
    assert now["mode"] == "idle" and now["run_id"] is None
    (stored,) = live_fleet.rows_of("SELECT end_reason FROM runs WHERE id = ?", run["id"])
    assert stored["end_reason"] == "stopped"
