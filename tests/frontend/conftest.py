"""Browser tests of the tablet app: a live fleet on loopback for the whole session, and a
Playwright page per test on Debian's Chromium.

``live_fleet`` (session): a real server process (``tests.fleet.LiveServer``) on a SQLite file,
one account of each role with a known password, a field with rows, two simulated robots
driving with the real agent (``sim.fleet_robot.serve`` in threads; noise perception keeps the
CPU low) and a third robot that is registered but never connects (its link is down).

``page`` (function): a fresh browser context at 1280x800 on the session's one Chromium that
aborts every request to another origin, and fails the test if any was made, or if the page
logged a console error or threw (``phone_page`` at 390x844, ``touch_phone_page`` also with a
touchscreen). See tests/frontend/README.md.

``clip_robot`` (session): a robot registered through the API that uploads clips with its key
(``ClipRobot.upload_clip``), as a robot does (docs/flywheel.md).
"""

from __future__ import annotations

import contextlib
import hashlib
import re
import sqlite3
import threading
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx
import pytest
from fastapi.testclient import TestClient
from playwright import sync_api as playwright_sync

from app.config import Settings
from app.main import create_app
from app.services.people import create_user
from cropfollow_tools.fleet_demo import Api, seed
from sim.fleet_robot import SimRobotSpec, serve
from tests.fleet import PASSWORD, LiveServer, make_settings
from tests.waiting import until

CHROMIUM = Path("/usr/bin/chromium")  # Debian's; Playwright's own download is not used
CHROMIUM_ARGS = [
    "--no-sandbox",  # root in a container has no user namespace for the sandbox
    "--disable-gpu",
    "--disable-dev-shm-usage",  # /dev/shm is small in containers
    "--disable-background-networking",  # no update checks or safe-browsing calls
]
TABLET = {"width": 1280, "height": 800}  # a 10" tablet in landscape, the app's first target
PHONE = {"width": 390, "height": 844}
ROWS = 12  # the field's rows
ROW_LENGTH_M = 30.0  # each sim row: ~40 s at 0.8 m/s, long enough to watch progress move
ROBOT_READY_S = 60.0  # two sim robots start and report their model on a loaded 2-core box
ACTION_TIMEOUT_MS = 10_000  # Playwright's wait for an element; the default 30 s hides hangs


@dataclass(frozen=True)
class Account:
    name: str
    password: str
    role: str


@dataclass
class LiveFleet:
    """The session's fleet: its URL, accounts, field and robots, and helpers to call its API
    and read its database (read-only) in assertions."""

    url: str  # http://127.0.0.1:PORT, the app's origin
    db_path: Path
    accounts: dict[str, Account]  # role → account
    tokens: dict[str, str]  # role → bearer token (logged in through the API)
    field_id: int
    rows: int
    robot_ids: tuple[int, int]  # the two sim robots that drive
    offline_robot_id: int  # registered, never connected
    server: LiveServer

    def api(self, role: str, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        """``METHOD /api/v1PATH`` as ROLE; the JSON answer (None for 204). An error status
        raises ``ApiError`` with its status and body, so a test can assert refusals."""
        r = httpx.request(
            method,
            f"{self.url}/api/v1{path}",
            json=body,
            headers={"Authorization": f"Bearer {self.tokens[role]}"},
            timeout=30,
        )
        if r.status_code >= 400:
            raise ApiError(r.status_code, r.text)
        return r.json() if r.content else None

    @contextlib.contextmanager
    def db(self) -> Iterator[sqlite3.Connection]:
        """The server's SQLite database, read-only (rows as ``sqlite3.Row``)."""
        conn = sqlite3.connect(f"file:{self.db_path}?mode=ro", uri=True, timeout=10)
        conn.row_factory = sqlite3.Row
        try:
            yield conn
        finally:
            conn.close()

    def rows_of(self, sql: str, *params: Any) -> list[dict[str, Any]]:
        """``SELECT …`` on the server's database (read-only); each row as a dict."""
        with self.db() as conn:
            return [dict(r) for r in conn.execute(sql, params)]

    def robot(self, robot_id: int) -> dict[str, Any]:
        return self.api("viewer", "GET", f"/robots/{robot_id}")

    def make_idle(self, robot_id: int, timeout_s: float = 30.0) -> dict[str, Any]:
        """Bring a sim robot back to idle for the next test: stop its run, reset its e-stop,
        and wait until it reports idle with no run. Returns its record."""
        now = self.robot(robot_id)
        if now["run_id"] and now["mode"] not in ("estop", "idle", None):
            self.api("agronomist", "POST", f"/robots/{robot_id}/commands", {"name": "stop"})
        if now["estop"]:
            self.api("agronomist", "POST", f"/robots/{robot_id}/commands", {"name": "reset_estop"})
        return until(
            lambda: (
                (
                    (r := self.robot(robot_id))["mode"] == "idle"
                    and not r["estop"]
                    and not r["run_id"]
                )
                and r
            ),
            timeout_s=timeout_s,
            what=f"robot {robot_id} to be idle",
        )

    def start_run(self, robot_id: int, row: str, speed_mps: float = 0.8) -> dict[str, Any]:
        """Start a run on ROW through the API (as the agronomist); the run."""
        return self.api(
            "agronomist",
            "POST",
            f"/robots/{robot_id}/runs",
            {
                "field_id": self.field_id,
                "row": row,
                "speed_mps": speed_mps,
                "growth_stage": "early",
            },
        )


class ApiError(Exception):
    def __init__(self, status: int, body: str) -> None:
        super().__init__(f"HTTP {status}: {body}")
        self.status, self.body = status, body


def _make_admin(settings: Settings) -> None:
    """The first admin, written straight into the migrated database (as `server add-user`
    does, without its interpreter start); the others are made through the API."""
    app = create_app(settings)
    with TestClient(app), app.state.db.write() as conn:  # start-up migrates the database
        create_user(conn, "admin", "admin", PASSWORD)


@pytest.fixture(scope="session")
def live_fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveFleet]:
    home = tmp_path_factory.mktemp("live-fleet")
    settings = make_settings(home)
    _make_admin(settings)
    accounts = {role: Account(role, PASSWORD, role) for role in ("admin", "agronomist", "viewer")}
    stop = threading.Event()
    threads: list[threading.Thread] = []
    with LiveServer(settings) as server:
        admin = Api(server.http)
        admin.login("admin", PASSWORD)
        made = seed(
            admin,
            {r: (a.name, a.password) for r, a in accounts.items()},
            ["sim-1", "sim-2", "offline-3"],
            ROWS,
            ROW_LENGTH_M,
            field_name="north-40",
        )
        tokens = {r: Api(server.http).login(a.name, a.password) for r, a in accounts.items()}
        for name in ("sim-1", "sim-2"):
            robot_id, key = made.robots[name]
            spec = SimRobotSpec(
                server.http,
                robot_id,
                key,
                home / f"outbox-{name}.db",
                row_length_m=ROW_LENGTH_M,
                pace=1.0,  # real time: a row lasts while a test watches it
            )
            t = threading.Thread(
                target=serve, args=(spec, stop, lambda m: None), name=name, daemon=True
            )
            t.start()
            threads.append(t)
        fleet = LiveFleet(
            url=server.http,
            db_path=settings.db,
            accounts=accounts,
            tokens=tokens,
            field_id=made.field_id,
            rows=ROWS,
            robot_ids=(made.robots["sim-1"][0], made.robots["sim-2"][0]),
            offline_robot_id=made.robots["offline-3"][0],
            server=server,
        )
        for robot_id in fleet.robot_ids:
            until(
                lambda robot_id=robot_id: fleet.robot(robot_id)["model_version"],
                timeout_s=ROBOT_READY_S,
                what=f"sim robot {robot_id} to report",
            )
        try:
            yield fleet
        finally:
            stop.set()
            for t in threads:
                t.join(30)


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """The session's one Chromium (a launch costs ~1 s; each test gets its own context)."""
    if not CHROMIUM.exists():
        pytest.fail(
            f"{CHROMIUM} is missing: install Debian's chromium (`apt-get install -y chromium` "
            "as root, or `make test`, which does it)"
        )
    with playwright_sync.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@dataclass
class AppPage:
    """A Playwright ``Page`` on the app (every Page method works on this object too) with the
    test's helpers. ``foreign`` lists requests to other origins (aborted), ``errors`` the
    console errors and uncaught exceptions; either fails the test at its end."""

    pw: Any  # playwright.sync_api.Page
    fleet: LiveFleet
    shots: Path  # where shot() writes
    foreign: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    allowed: list[re.Pattern[str]] = field(default_factory=list)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.pw, name)

    def open(self, path: str = "/") -> None:
        """Go to PATH on the app's origin and wait for the page's scripts to load."""
        self.pw.goto(self.fleet.url + path, wait_until="load")

    def login(self, role: str, next_path: str = "/") -> None:
        """Log in as ROLE's account through the app's login form (the fields labelled "User
        name" and "Password", the "Log in" button), then wait to leave /login."""
        account = self.fleet.accounts[role]
        self.open(f"/login?next={quote(next_path, safe='/')}")  # its own query kept whole
        self.pw.get_by_label("User name").fill(account.name)
        self.pw.get_by_label("Password").fill(account.password)
        self.pw.get_by_role("button", name="Log in").click()
        self.pw.wait_for_url(lambda url: urlsplit(url).path != "/login")

    def shot(self, name: str, full_page: bool = False) -> Path:
        """A screenshot NAME.png in the test's tmp dir (look at it); its path."""
        path = self.shots / f"{name}.png"
        self.pw.screenshot(path=str(path), full_page=full_page)
        return path

    def allow_console_error(self, pattern: str) -> None:
        """A console error this test expects (regex), e.g. the browser's own line for a 401
        the test provokes: "Failed to load resource: .* 401"."""
        self.allowed.append(re.compile(pattern))

    def unexpected_errors(self) -> list[str]:
        return [e for e in self.errors if not any(p.search(e) for p in self.allowed)]


def _context(
    browser: Any, fleet: LiveFleet, viewport: dict[str, int], tmp: Path, **options: Any
) -> AppPage:
    """``options``: more of Playwright's context options (``has_touch=True`` for a
    touchscreen)."""
    origin = fleet.url
    ctx = browser.new_context(
        viewport=viewport, base_url=origin, service_workers="block", **options
    )
    ctx.set_default_timeout(ACTION_TIMEOUT_MS)
    page = AppPage(ctx.new_page(), fleet, tmp)

    def gate(route: Any) -> None:
        # the app must work with no internet: nothing may leave the server's origin
        page.foreign.append(route.request.url)
        route.abort("blockedbyclient")

    # Only what is NOT on the origin is routed: the pattern is matched inside Playwright's
    # driver, so the app's own requests (and its stream) never wait on this process. A
    # request the page's CSP already blocked never gets here; it logs a console error.
    ctx.route(re.compile(rf"^(?!{re.escape(origin)}/)(?!data:|blob:|about:)"), gate)
    page.pw.on(
        "console",
        lambda m: m.type == "error" and page.errors.append(f"console: {m.text} ({m.location})"),
    )
    page.pw.on("pageerror", lambda e: page.errors.append(f"page error: {e}"))
    return page


def _finish(page: AppPage) -> None:
    page.pw.context.close()
    problems = [f"request to another origin: {u}" for u in page.foreign]
    problems += page.unexpected_errors()
    if problems:
        pytest.fail("the page misbehaved:\n" + "\n".join(problems), pytrace=False)


@pytest.fixture
def page(browser: Any, live_fleet: LiveFleet, tmp_path: Path) -> Iterator[AppPage]:
    """The app in a fresh tablet-sized (1280x800) browser context on the live fleet."""
    p = _context(browser, live_fleet, TABLET, tmp_path)
    yield p
    _finish(p)


@pytest.fixture
def phone_page(browser: Any, live_fleet: LiveFleet, tmp_path: Path) -> Iterator[AppPage]:
    """As ``page``, at a phone's 390x844."""
    p = _context(browser, live_fleet, PHONE, tmp_path)
    yield p
    _finish(p)


@pytest.fixture
def touch_phone_page(browser: Any, live_fleet: LiveFleet, tmp_path: Path) -> Iterator[AppPage]:
    """As ``phone_page``, with a touchscreen (touch events and touch pointers)."""
    p = _context(browser, live_fleet, PHONE, tmp_path, has_touch=True)
    yield p
    _finish(p)


CLIP_CHUNK_BYTES = 1024 * 1024  # the upload's largest PATCH body (docs/flywheel.md)


@dataclass(frozen=True)
class ClipRobot:
    """A robot registered through the API that uploads clips with its own key, as a robot
    does (docs/flywheel.md, "Upload"); it never holds a link."""

    fleet: LiveFleet
    id: int
    name: str
    key: str

    def upload_clip(self, data: bytes, meta: dict[str, Any]) -> str:
        """POST the clip, PATCH its bytes in chunks; its sha256 once the server stored it."""
        digest = hashlib.sha256(data).hexdigest()
        auth = {"Authorization": f"Bearer {self.key}"}
        begun = httpx.post(
            f"{self.fleet.url}/api/v1/robots/{self.id}/clips",
            json={"sha256": digest, "bytes": len(data), "meta": meta},
            headers=auth,
            timeout=30,
        )
        assert begun.status_code in (200, 201), begun.text
        offset = begun.json()["offset"]
        while offset < len(data):
            chunk = data[offset : offset + CLIP_CHUNK_BYTES]
            r = httpx.patch(
                f"{self.fleet.url}/api/v1/clips/{digest}",
                content=chunk,
                headers={
                    **auth,
                    "Upload-Offset": str(offset),
                    "Content-Type": "application/octet-stream",
                },
                timeout=30,
            )
            assert r.status_code == 204, r.text
            offset = int(r.headers["Upload-Offset"])
        stored = self.fleet.api("viewer", "GET", f"/clips/{digest}")
        assert stored["state"] == "stored", stored
        return digest


@pytest.fixture(scope="session")
def clip_robot(live_fleet: LiveFleet) -> ClipRobot:
    """A robot of the session's own that uploads clips (a fresh name: no other test's)."""
    made = live_fleet.api("admin", "POST", "/robots", {"name": f"clips-{uuid.uuid4().hex[:6]}"})
    return ClipRobot(live_fleet, made["id"], made["name"], made["key"])
