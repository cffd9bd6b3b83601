"""Screenshots of the tablet app's main screens against the served fleet demo, for people to
look at (`make demo` → out/demo/ui/) and for docs/app.md.

Headless Chromium (Debian's, through Playwright) at a 10" tablet's 1280x800 (and the fleet at
a phone's 390x844): the fleet, a robot with its camera preview, starting a row, a help
request, the interventions dashboard and a rollout. Each screen is shot once what it shows
has arrived (cards, a camera frame, a help request…); a screen whose content did not come in
time is still shot, and the log says what was missing.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from playwright.sync_api import TimeoutError as PlaywrightTimeout
from playwright.sync_api import sync_playwright

from cropfollow_tools.fleet_demo import (
    ADMIN,
    ADMIN_PASSWORD,
    DEMO_ACCOUNTS,
    POLL_S,
    ServedFleet,
    ServeOptions,
)

CHROMIUM = Path("/usr/bin/chromium")  # Debian's; Playwright's own browser download is not used
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
]
TABLET = {"width": 1280, "height": 800}
PHONE = {"width": 390, "height": 844}
MOVING_M = 3.0  # a run this far along: the robots are visibly driving
WAIT_S = 60.0  # for the robots to get going, a camera frame, a screen's content
HELP_WAIT_S = 90.0  # the first robot asks at its first row's scripted obstacle (fleet_demo)


@dataclass
class Shots:
    """What was taken, and what was missing from a screen when it was taken."""

    taken: list[Path] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)


def _wait(check: Any, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.5)
    return None


def _login(page: Any, base: str, name: str, password: str) -> None:
    page.goto(f"{base}/login", wait_until="load")
    page.get_by_label("User name").fill(name)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Log in").click()
    page.wait_for_url(lambda url: not url.rstrip("/").endswith("/login"))


def _shoot(page: Any, shots: Shots, out: Path, name: str, ready: str | None, log: Any) -> None:
    """Shoot NAME.png once the selector READY is visible (or after WAIT_S, saying so)."""
    if ready is not None:
        try:
            page.locator(ready).first.wait_for(state="visible", timeout=WAIT_S * 1000)
        except PlaywrightTimeout:  # shoot what is there
            shots.missing.append(f"{name}: {ready} did not appear in {WAIT_S:.0f} s")
        else:
            page.locator(ready).first.scroll_into_view_if_needed()
    try:  # the screen's REST loads, shown as "Loading…" until they answer
        page.wait_for_function(
            "() => !document.querySelector('main')?.innerText.includes('Loading')",
            timeout=WAIT_S * 1000,
        )
    except PlaywrightTimeout:
        shots.missing.append(f"{name}: still loading after {WAIT_S:.0f} s")
    page.wait_for_timeout(1000)  # let the last stream events and images paint
    path = out / f"{name}.png"
    page.screenshot(path=str(path))
    shots.taken.append(path)
    log(f"  {path}")


def take(fleet: ServedFleet, out: Path, log: Any = print) -> Shots:
    """The main screens of the app at ``fleet.url`` into OUT/*.png."""
    if not CHROMIUM.exists():
        raise OSError(
            f"the screenshots need Debian's chromium at {CHROMIUM}: "
            "apt-get install -y chromium (as root)"
        )
    assert fleet.api is not None and fleet.seeded is not None
    out.mkdir(parents=True, exist_ok=True)
    shots = Shots()
    base = fleet.url
    driving, waiting = fleet.driving_ids[0], fleet.robot_ids[-1]
    moving = _wait(
        lambda: any(
            (r.get("distance_along_row_m") or 0) >= MOVING_M
            for r in fleet.api.get("/robots")["items"]  # type: ignore[union-attr]
        ),
        WAIT_S,
    )
    if not moving:
        shots.missing.append(f"no robot had driven {MOVING_M} m of a row in {WAIT_S:.0f} s")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:

            def tab(viewport: dict[str, int], name: str, password: str) -> Any:
                page = browser.new_context(viewport=viewport).new_page()
                page.on(
                    "console", lambda m: m.type == "error" and shots.console_errors.append(m.text)
                )
                _login(page, base, name, password)
                return page

            def shot(page: Any, path: str, name: str, ready: str) -> None:
                page.goto(f"{base}{path}", wait_until="load")
                _shoot(page, shots, out, name, ready, log)

            agronomist = DEMO_ACCOUNTS["agronomist"]
            phone = tab(PHONE, *agronomist)
            shot(phone, "/", "fleet-phone", "[data-testid=robot-card]")
            shot(phone, f"/robots/{driving}", "robot-phone", "[data-testid=camera-frame]")
            phone.context.close()
            page = tab(TABLET, *agronomist)
            shot(page, "/", "fleet", "[data-testid=robot-card]")
            shot(page, f"/robots/{driving}", "robot", "[data-testid=camera-frame]")
            shot(page, "/start", "start-row", "[data-testid=step-2]")
            admin = tab(TABLET, ADMIN, ADMIN_PASSWORD)
            rollout = fleet.start_rollout([waiting])
            log(f"  rollout {rollout} of {fleet.model_version} to robot {waiting}")
            shot(admin, "/models", "rollout", "[data-testid=rollout]")
            admin.context.close()
            log(f"  waiting up to {HELP_WAIT_S:.0f} s for a robot to ask for help…")
            asked = _wait(
                lambda: fleet.api.get("/help-requests?state=open")["items"],  # type: ignore[union-attr]
                HELP_WAIT_S,
            )
            if not asked:
                shots.missing.append(f"no robot asked for help in {HELP_WAIT_S:.0f} s")
            shot(page, "/help", "help-request", "[data-testid=help-card]")
            # last: by now the robots have driven a few rows (and asked for help) to count
            shot(page, "/dashboard", "dashboard", "[data-testid=dashboard-total]")
            page.context.close()
        finally:
            browser.close()
    return shots


def screenshots_of_demo(
    out: Path, options: ServeOptions, shots_dir: Path, log: Any = print
) -> Shots:
    """`cropfollow sim fleet-demo --serve --screenshots DIR`: serve the demo fleet, drive it
    until every screen has something to show, shoot, stop."""
    with ServedFleet(out, options, log) as fleet:
        log(fleet.banner().splitlines()[0])
        done = threading.Event()

        def drive() -> None:
            while not done.is_set():
                fleet.tick()
                done.wait(POLL_S)

        ticker = threading.Thread(target=drive, name="demo-rows", daemon=True)
        ticker.start()
        try:
            log(f"screenshots of the app into {shots_dir}/:")
            shots = take(fleet, shots_dir, log)
        finally:
            done.set()
            ticker.join(30)
    for what in shots.missing:
        log(f"  note: {what}")
    for text in shots.console_errors:
        log(f"  console error in the app: {text}")
    return shots
