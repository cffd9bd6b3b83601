"""`cropfollow bench ui`: the tablet app in headless Chromium against a fleet under load.

A server process on loopback (SQLite in a temporary folder); load processes play ROBOTS
robot links (``robot_agent.link.LinkClient``, each with its durable outbox): LOADED of them
produce telemetry at RATE messages/s in all, as `cropfollow bench ingest` does, and every
robot reports its status once a second. The robot whose e-stop is measured (one of the
loaded ones) runs in a process of its own, as a real robot is its own machine. The browser (Chromium through Playwright, 1280x800)
is logged in as an admin.

Measured, each repeat:
- e-stop: TAPS taps on a robot screen's E-STOP → that robot's command handler in its
  process (the tap's time is the browser's click event, ``performance.timeOrigin +
  event.timeStamp``; the handler's ``time.time()``; one clock, one machine), and tap → the
  button showing "done" (the robot's ack back through the server and the commands stream);
  and the tap's way hop by hop (HOPS: the browser, the server, the link);
- status → card: a robot's status with a new battery level entering its outbox → the
  fleet screen's card showing it (seen in a ``requestAnimationFrame`` callback: on screen
  at the next paint);
- frame time on the fleet screen with all ROBOTS cards, while the statuses stream in: the
  intervals between ``requestAnimationFrame`` callbacks (16.7 ms at 60 Hz).

Reported: p50 / p95 / p99 of each per repeat, and the median, min and max over repeats.
Target (docs/app.md, "Tests and benchmark"): tap → handler ≤ 250 ms p99 under the ingest
load of 20 robots; DESIGN.md's 200 ms is for the POST alone, without a browser in the path.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing
import queue
import tempfile
import time
import urllib.parse
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from playwright.sync_api import sync_playwright

from cropfollow.messages import Command, CommandAckBody, StatusBody, TelemetryBody
from cropfollow_tools.bench.ingest import TICK_S
from cropfollow_tools.child_processes import die_with_multiprocessing_parent
from cropfollow_tools.local_server import START_TIMEOUT_S, LocalServer, request_json
from robot_agent.link import LinkClient, Outbox

ESTOP_TARGET_MS = 250.0  # docs/app.md: tap → the sim robot's handler, p99, under ingest load
STATUS_EVERY_S = 1.0  # each robot's status, as the agent sends it while idle
WATCHED_STATUS_EVERY_S = 0.5  # the watched robot's battery changes this often
NAV_TIMEOUT_MS = 90_000  # a page load on a saturated server; beyond it the run fails
TAP_TIMEOUT_S = 15.0  # a tap whose command has not reached the robot by then counts as lost
ADMIN, ADMIN_PASSWORD = "bench-admin", "bench-password-1"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
]
VIEWPORT = {"width": 1280, "height": 800}
# the e-stop's way, timed hop by hop: the click to the browser sending the POST (the page's
# JavaScript and the network stack, from Resource Timing), the POST to the server's answer,
# and the POST to the robot's handler (the server's work and the robot link)
HOPS = {
    "tap_to_request_ms": "tap → POST sent",
    "request_to_response_ms": "POST sent → server answered",
    "request_to_handler_ms": "POST sent → robot's handler",
}

# In every page: taps (click, capture phase), the moments the e-stop line turns "done", the
# watched card's battery as shown, and the frame intervals, all in epoch milliseconds.
PROBE_JS = """
(() => {
  const b = (window.__bench = { taps: [], posts: [], done: [], battery: [], frames: [], watch: null });
  const now = () => performance.timeOrigin + performance.now();
  const at = (t) => performance.timeOrigin + t;
  // each e-stop POST's life in the browser's network stack (Resource Timing)
  performance.setResourceTimingBufferSize(100000);
  new PerformanceObserver((list) => {
    for (const e of list.getEntries()) {
      if (e.name.endsWith("/estop")) {
        b.posts.push({ start: at(e.startTime), request: at(e.requestStart),
                       response: at(e.responseStart), end: at(e.responseEnd) });
      }
    }
  }).observe({ type: "resource", buffered: true });
  document.addEventListener("click", (e) => b.taps.push(performance.timeOrigin + e.timeStamp), true);
  let last = null, wasDone = false, shown = null;
  const frame = (t) => {
    const at = performance.timeOrigin + t;
    if (last !== null) b.frames.push(at - last);
    last = at;
    const done = !!document.querySelector('[data-testid=estop-line][data-state=done]');
    if (done && !wasDone) b.done.push(now());
    wasDone = done;
    if (b.watch !== null) {
      const card = document.querySelector(`[data-testid=robot-card][data-robot="${b.watch}"]`);
      const m = card && card.innerText.match(/(\\d+) %/);
      if (m && m[1] !== shown) { shown = m[1]; b.battery.push([Number(m[1]), now()]); }
    }
    requestAnimationFrame(frame);
  };
  requestAnimationFrame(frame);
})();
"""


def _percentiles(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"p50": None, "p95": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(xs)
    return {
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": len(xs),
    }


@dataclass(frozen=True)
class RobotGroup:
    """Robots played by one load process: the first ``producing`` of them send telemetry at
    ``rate_each`` messages/s; ``watched`` (if among them) changes its battery every
    WATCHED_STATUS_EVERY_S; with ``handler``, the first robot's command handler reports each
    command's arrival."""

    robots: list[tuple[int, str]]
    producing: int
    rate_each: float
    watched: int | None = None
    handler: bool = False


def _load_process(
    ws: str, group: RobotGroup, outboxes: str, events: Any, ready: Any, stop: Any
) -> None:
    die_with_multiprocessing_parent()  # never outlives the benchmark, however it ends
    asyncio.run(_robots(ws, group, Path(outboxes), events, ready, stop))


async def _robots(
    ws: str, group: RobotGroup, outboxes: Path, events: Any, ready: Any, stop: Any
) -> None:
    def on_command(cmd: Command) -> CommandAckBody:
        events.put(("command", cmd.name, cmd.id, time.time() * 1e3))
        return CommandAckBody(command_id=cmd.id, state="done")

    robots = group.robots
    boxes = [Outbox(outboxes / f"outbox-{rid}.db") for rid, _key in robots]
    clients = [
        LinkClient(
            ws,
            rid,
            key,
            box,
            on_command=on_command if group.handler and i == 0 else None,
            batch_size=500,
        )
        for i, ((rid, key), box) in enumerate(zip(robots, boxes, strict=True))
    ]
    stops = [asyncio.Event() for _ in clients]
    tasks = [asyncio.create_task(c.run(s)) for c, s in zip(clients, stops, strict=True)]
    per_tick = group.rate_each * TICK_S
    owed = [0.0] * group.producing
    t0 = time.perf_counter()
    tick, battery = 0, 10
    next_status = [0.0] * len(clients)
    next_watched = 0.0
    watched_i = next((i for i, (rid, _k) in enumerate(robots) if rid == group.watched), None)
    announced = False
    while not stop.is_set():
        now = time.perf_counter()
        for i in range(group.producing):
            owed[i] += per_tick
            n = int(owed[i])
            owed[i] -= n
            if n:
                boxes[i].put_many(
                    [
                        TelemetryBody(
                            run_id=None,
                            distance_along_row_m=tick * 0.025,
                            heading_deg=1.0,
                            distance_ratio=0.5,
                        )
                        for _ in range(n)
                    ]
                )
                clients[i].notify()
        for i, c in enumerate(clients):
            if i != watched_i and now >= next_status[i]:
                boxes[i].put(StatusBody(mode="idle", battery_pct=80.0, agent_version="bench"))
                c.notify()
                next_status[i] = now + STATUS_EVERY_S
        if watched_i is not None and now >= next_watched:
            battery = 10 + (battery - 9) % 90  # 10…99, each value a minute apart at 2 Hz
            boxes[watched_i].put(
                StatusBody(mode="idle", battery_pct=float(battery), agent_version="bench")
            )
            events.put(("status", battery, None, time.time() * 1e3))
            clients[watched_i].notify()
            next_watched = now + WATCHED_STATUS_EVERY_S
        if not announced and all(c.connects for c in clients):
            ready.set()
            announced = True
        tick += 1
        await asyncio.sleep(max(0.0, t0 + tick * TICK_S - time.perf_counter()))
    for s in stops:
        s.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    for box in boxes:
        box.close()


def robot_groups(
    ids: list[tuple[int, str]], loaded: int, rate: float
) -> tuple[RobotGroup, RobotGroup]:
    """The measured robot (the first; one of the loaded ones) in a process of its own, as a
    real robot is its own machine, and the others together in a second process: sharing
    one event loop with nineteen robots' outbox writes, its handler had waited its turn
    behind theirs, which a real robot never does."""
    rate_each = rate / loaded
    measured = RobotGroup(ids[:1], 1, rate_each, handler=True)
    others = RobotGroup(ids[1:], loaded - 1, rate_each, watched=ids[-1][0])
    return measured, others


@dataclass(frozen=True)
class UiRepeat:
    tap_to_handler_ms: dict[str, float | None]
    tap_to_done_ms: dict[str, float | None]
    hops_ms: dict[str, dict[str, float | None]]  # the tap's way to the robot, hop by hop (HOPS)
    status_to_card_ms: dict[str, float | None]
    frame_ms: dict[str, float | None]
    long_frames: float  # share of frames over 50 ms (a "long task" by RAIL's measure)
    taps_lost: int  # the command never reached the robot's handler in TAP_TIMEOUT_S
    taps_not_done: int  # the button never showed "done" in TAP_TIMEOUT_S


@dataclass(frozen=True)
class UiBench:
    robots: int
    loaded: int
    rate: float
    taps: int
    seconds: float
    repeats: list[UiRepeat]

    def spread(self, metric: str, stat: str) -> tuple[float, float, float] | None:
        xs = [getattr(r, metric)[stat] for r in self.repeats]
        xs = [x for x in xs if x is not None]
        return (float(np.median(xs)), min(xs), max(xs)) if xs else None

    def lines(self) -> list[str]:
        out = [
            f"ui: headless Chromium {VIEWPORT['width']}x{VIEWPORT['height']}, {self.robots} robot "
            f"links ({self.loaded} producing {self.rate:.0f} telemetry messages/s, all reporting "
            f"status at {1 / STATUS_EVERY_S:.0f} Hz); {len(self.repeats)} repeats of {self.taps} "
            f"e-stop taps and {self.seconds:.0f} s on the fleet screen",
            "median over repeats (min – max):",
        ]
        names = {
            "tap_to_handler_ms": "e-stop tap → robot's handler",
            "tap_to_done_ms": "e-stop tap → button shows done",
            "status_to_card_ms": "robot status → card on screen",
            "frame_ms": f"fleet screen frame time ({self.robots} cards)",
        }
        for metric, label in names.items():
            parts = []
            for stat in ("p50", "p95", "p99", "max"):
                s = self.spread(metric, stat)
                parts.append(f"{stat} {s[0]:.0f} ms ({s[1]:.0f}–{s[2]:.0f})" if s else f"{stat} –")
            out.append(f"  {label}: " + ", ".join(parts))
        for hop, label in HOPS.items():
            parts = []
            for stat in ("p50", "p99", "max"):
                xs = [
                    r.hops_ms[hop][stat] for r in self.repeats if r.hops_ms[hop][stat] is not None
                ]
                parts.append(
                    f"{stat} {np.median(xs):.0f} ms ({min(xs):.0f}–{max(xs):.0f})"
                    if xs
                    else f"{stat} –"
                )
            out.append(f"    {label}: " + ", ".join(parts))
        long = [r.long_frames for r in self.repeats]
        out.append(
            f"  frames over 50 ms: median {np.median(long) * 100:.1f} % "
            f"({min(long) * 100:.1f}–{max(long) * 100:.1f} %)"
        )
        lost = sum(r.taps_lost for r in self.repeats)
        not_done = sum(r.taps_not_done for r in self.repeats)
        if not_done:
            out.append(f"  {not_done} taps never showed done within {TAP_TIMEOUT_S:.0f} s")
        p99 = self.spread("tap_to_handler_ms", "p99")
        verdict = (
            "met"
            if p99 and p99[2] <= ESTOP_TARGET_MS and not lost
            else "NOT met"
            if p99
            else "not measured"
        )
        out.append(
            f"target: tap → handler p99 ≤ {ESTOP_TARGET_MS:.0f} ms in every repeat: {verdict}"
            + (f" ({lost} taps never reached the robot)" if lost else "")
        )
        return out


def _pair_status(sent: list[tuple[int, float]], shown: list[tuple[int, float]]) -> list[float]:
    """Status → card latencies: each value shown, against its latest send before it."""
    out = []
    for value, t_shown in shown:
        before = [t for v, t in sent if v == value and t <= t_shown]
        if before:
            out.append(t_shown - max(before))
    return out


def bench_ui(
    robots: int = 100,
    loaded: int = 20,
    rate: float = 6000.0,
    taps: int = 30,
    seconds: float = 20.0,
    repeats: int = 3,
    log: Any = print,
) -> UiBench:
    if robots < 2 or not (1 <= loaded <= robots) or rate < 0:
        raise ValueError(
            "give --robots 2 or more (the measured robot and the watched one) and --loaded "
            "in 1..--robots, with --rate ≥ 0"
        )
    if taps < 1 or seconds <= 0 or repeats < 1:
        raise ValueError("--taps, --seconds and --repeats must be positive")
    if not CHROMIUM.exists():
        raise OSError(
            f"bench ui needs Debian's chromium at {CHROMIUM}: apt-get install -y chromium"
        )
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        server = LocalServer(root / "fleet.db")
        server.cli(
            "add-user", ADMIN, "--role", "admin", env={"CROPFOLLOW_NEW_PASSWORD": ADMIN_PASSWORD}
        )
        server.start()
        ctx = multiprocessing.get_context("spawn")
        events, stop = ctx.Queue(), ctx.Event()
        loads: list[Any] = []
        try:
            base = f"{server.http}/api/v1"
            form = urllib.parse.urlencode({"username": ADMIN, "password": ADMIN_PASSWORD})
            token = request_json(f"{base}/auth/token", form.encode())["access_token"]
            auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
            made = [
                request_json(
                    f"{base}/robots", json.dumps({"name": f"bench-{i:03d}"}).encode(), auth
                )
                for i in range(robots)
            ]
            ids = [(r["id"], r["key"]) for r in made]
            target, watched = ids[0][0], ids[-1][0]
            for group in robot_groups(ids, loaded, rate):
                ready = ctx.Event()
                proc = ctx.Process(
                    target=_load_process,
                    args=(server.ws, group, str(root), events, ready, stop),
                    daemon=True,
                )
                proc.start()
                loads.append(proc)
                if not ready.wait(START_TIMEOUT_S * 2):
                    raise RuntimeError(f"the {len(group.robots)} robot links did not all connect")
            log(f"{robots} robot links connected ({loaded} under load); the browser starts")
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
                try:
                    page = browser.new_context(viewport=VIEWPORT).new_page()
                    page.add_init_script(PROBE_JS)
                    page.goto(f"{server.http}/login", wait_until="domcontentloaded")
                    page.get_by_label("User name").fill(ADMIN)
                    page.get_by_label("Password").fill(ADMIN_PASSWORD)
                    page.get_by_role("button", name="Log in").click()
                    page.wait_for_url(lambda url: not url.rstrip("/").endswith("/login"))
                    results = []
                    for k in range(repeats):
                        r = _repeat(
                            page, server.http, target, watched, robots, taps, seconds, events
                        )
                        log(
                            f"repeat {k + 1}: tap → handler p99 {r.tap_to_handler_ms['p99'] or 0:.0f} ms, "
                            f"status → card p99 {r.status_to_card_ms['p99'] or 0:.0f} ms, "
                            f"frame p99 {r.frame_ms['p99'] or 0:.0f} ms"
                        )
                        results.append(r)
                finally:
                    browser.close()
        finally:
            stop.set()
            for proc in loads:
                proc.join(30)
            server.stop()
    return UiBench(robots, loaded, rate, taps, seconds, results)


def _drain(events: Any) -> list[tuple[str, Any, Any, float]]:
    out = []
    while True:
        try:
            out.append(events.get_nowait())
        except queue.Empty:
            return out


def _repeat(
    page: Any,
    http: str,
    target: int,
    watched: int,
    robots: int,
    taps: int,
    seconds: float,
    events: Any,
) -> UiRepeat:
    # e-stop taps on the target robot's screen
    page.goto(f"{http}/robots/{target}", wait_until="domcontentloaded", timeout=NAV_TIMEOUT_MS)
    button = page.locator("[data-testid=estop]")
    button.wait_for(state="visible")
    page.wait_for_function("() => !document.querySelector('[data-testid=estop]').disabled")
    _drain(events)
    handler_ms: list[float] = []
    done_ms: list[float] = []
    lost = not_done = 0
    hops: dict[str, list[float]] = {k: [] for k in HOPS}
    arrivals: dict[str, float] = {}  # command id → when the robot's handler got it
    for _ in range(taps):
        n_done, n_posts = page.evaluate(
            "() => [window.__bench.done.length, window.__bench.posts.length]"
        )
        deadline = time.monotonic() + TAP_TIMEOUT_S
        cid = None
        try:
            with page.expect_response(
                lambda r: r.url.endswith(f"/robots/{target}/estop") and r.request.method == "POST",
                timeout=TAP_TIMEOUT_S * 1e3,
            ) as posted:
                button.click()
            cid = posted.value.json()["id"]
        except PlaywrightTimeout:
            pass  # no answer to the POST: the tap counts as lost below
        while cid is not None and cid not in arrivals and time.monotonic() < deadline:
            try:
                kind, name, got, t = events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if kind == "command" and name == "estop":
                arrivals[got] = t
        with contextlib.suppress(PlaywrightTimeout):  # "done" never shown: counted below
            page.wait_for_function(
                f"() => window.__bench.done.length > {n_done}",
                timeout=max(1.0, deadline - time.monotonic()) * 1e3,
            )
        probe = page.evaluate(
            "() => ({taps: window.__bench.taps, done: window.__bench.done, posts: window.__bench.posts})"
        )
        tap = probe["taps"][-1]
        post = probe["posts"][n_posts] if len(probe["posts"]) > n_posts else None
        if post is not None:
            hops["tap_to_request_ms"].append(post["request"] - tap)
            hops["request_to_response_ms"].append(post["response"] - post["request"])
        if cid in arrivals:
            handler_ms.append(arrivals[cid] - tap)
            if post is not None:
                hops["request_to_handler_ms"].append(arrivals[cid] - post["request"])
        else:
            lost += 1
        if len(probe["done"]) > n_done:
            done_ms.append(probe["done"][n_done] - tap)
        else:
            not_done += 1
        page.wait_for_timeout(200)  # a person's next tap is not instant either
    # the fleet screen: the watched card's status, and frame times, while the load runs
    page.goto(f"{http}/", wait_until="domcontentloaded", timeout=NAV_TIMEOUT_MS)
    page.wait_for_function(
        f"() => document.querySelectorAll('[data-testid=robot-card]').length >= {robots}",
        timeout=60_000,
    )
    _drain(events)
    page.evaluate(f"() => {{ window.__bench.frames = []; window.__bench.watch = {watched}; }}")
    page.wait_for_timeout(seconds * 1e3)
    probe = page.evaluate(
        "() => ({battery: window.__bench.battery, frames: window.__bench.frames})"
    )
    sent = [(v, t) for kind, v, _c, t in _drain(events) if kind == "status"]
    shown = [(int(v), t) for v, t in probe["battery"][1:]]  # the first is the value found
    frames = probe["frames"]
    return UiRepeat(
        tap_to_handler_ms=_percentiles(handler_ms),
        hops_ms={k: _percentiles(v) for k, v in hops.items()},
        tap_to_done_ms=_percentiles(done_ms),
        status_to_card_ms=_percentiles(_pair_status(sent, shown)),
        frame_ms=_percentiles(frames),
        long_frames=float(np.mean(np.asarray(frames) > 50.0)) if frames else 0.0,
        taps_lost=lost,
        taps_not_done=not_done,
    )


def as_json(b: UiBench) -> str:
    return json.dumps(asdict(b), indent=2) + "\n"
