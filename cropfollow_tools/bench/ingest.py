"""`cropfollow bench ingest`: a fleet of robot links on loopback against a real server.

The server runs as its own process (`cropfollow server run`, SQLite in a temporary folder);
this process plays ROBOTS robots, each with its own durable outbox and ``LinkClient``,
producing telemetry at RATE messages/s in all (20 Hz ticks), while a tablet holds a
server-sent-events stream of the fleet. Halfway through, the server is killed (SIGKILL)
and started again. At the end every outbox must be empty and the database must hold each
robot's sequence numbers 1..N exactly once.

Reported: acked messages/s per second of the run (median, min, max; restart included),
latency from a message entering the outbox to its ack (the ack follows the commit, so this
is latency to storage) as p50/p95/p99, and the loss / duplicate counts read from the
database file. With ``login_flood`` N, N anonymous clients meanwhile loop wrong-password
logins for the bench's admin (what a hostile client on the farm network can do), and the
e-stop latency shows whether password hashing delays the e-stop path.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import multiprocessing
import sqlite3
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cropfollow.messages import Command, CommandAckBody, StatusBody, TelemetryBody
from cropfollow_tools.child_processes import die_with_multiprocessing_parent
from cropfollow_tools.local_server import START_TIMEOUT_S, LocalServer, request_json
from robot_agent.link import LinkClient, Outbox

TICK_S = 0.05  # the agent's 20 Hz loop puts its telemetry in the outbox once per tick
ESTOP_EVERY_S = 0.5  # the tablet presses e-stop this often during the load
FLOOD_RETRY_S = 0.05  # a flooding client answered 429 tries again after this, not Retry-After
ADMIN_PASSWORD = "bench-password-1"


@dataclass
class RobotLoad:
    robot_id: int
    key: str
    outbox: Outbox
    put_s: dict[int, float] = field(default_factory=dict)
    latencies_s: list[float] = field(default_factory=list)
    acked_upto: int = 0
    produced: int = 0
    ack_times: list[tuple[float, int]] = field(default_factory=list)  # (time, newly acked)

    def on_ack(self, up_to: int) -> None:
        now = time.perf_counter()
        for seq in range(self.acked_upto + 1, up_to + 1):
            t = self.put_s.pop(seq, None)
            if t is not None:
                self.latencies_s.append(now - t)
        if up_to > self.acked_upto:
            self.ack_times.append((now, up_to - self.acked_upto))
            self.acked_upto = up_to


def _tablet(url: str, token: str, stop: threading.Event, counts: dict[str, int]) -> None:
    """A tablet's event stream; reconnects across the restart as EventSource does."""
    while not stop.is_set():
        try:
            req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
            with urllib.request.urlopen(req, timeout=5) as r:
                for line in r:
                    if line.startswith(b"event: "):
                        counts["events"] += 1
                    if stop.is_set():
                        return
        except OSError:
            time.sleep(0.2)


def _login_flood(base: str, user: str, stop: threading.Event, answers: Counter[int]) -> None:
    """One anonymous client logging in as ``user`` with a wrong password, as fast as answered."""
    body = f"username={user}&password=not-the-password-{threading.get_ident()}".encode()
    while not stop.is_set():
        try:
            urllib.request.urlopen(urllib.request.Request(f"{base}/auth/token", body), timeout=30)
            answers[200] += 1
        except urllib.error.HTTPError as exc:
            answers[exc.code] += 1
            if exc.code == 429:  # refused at once: retry soon (a hostile client would not wait)
                stop.wait(FLOOD_RETRY_S)
        except OSError:
            answers[0] += 1
            stop.wait(FLOOD_RETRY_S)


def _flood_process(base: str, user: str, clients: int, started: Any, stop: Any, out: Any) -> None:
    """``clients`` login loops in a process of their own: the flood's threads must not take
    the GIL from the robots' link clients and the e-stop handler measured in this one."""
    die_with_multiprocessing_parent()  # never outlives the benchmark, however it ends
    answers: Counter[int] = Counter()
    halt = threading.Event()
    threads = [
        threading.Thread(target=_login_flood, args=(base, user, halt, answers), daemon=True)
        for _ in range(clients)
    ]
    for t in threads:
        t.start()
    while not answers and not halt.wait(0.01):  # answered once: the flood is on
        pass
    started.set()
    stop.wait()
    halt.set()
    for t in threads:
        t.join(timeout=35)
    out.put(dict(answers))


def _check_storage(db: Path, loads: list[RobotLoad]) -> dict[str, int]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        rows = {
            r[0]: r[1:]
            for r in conn.execute(
                "SELECT robot_id, COUNT(*), COUNT(DISTINCT seq), MIN(seq), MAX(seq) FROM telemetry "
                "GROUP BY robot_id"
            )
        }
        statuses = dict(conn.execute("SELECT id, status_seq FROM robots").fetchall())
    finally:
        conn.close()
    sent = stored = duplicates = lost = 0
    for load in loads:
        n_sent = load.produced
        count, distinct, _lo, _hi = rows.get(load.robot_id, (0, 0, None, None))
        n_status = 1 if statuses.get(load.robot_id) else 0  # one status message per robot
        sent += n_sent
        stored += count + n_status
        duplicates += count - distinct
        lost += n_sent - distinct - n_status
    return {"sent": sent, "stored": stored, "duplicates": duplicates, "lost": lost}


async def _drive(
    url: str,
    loads: list[RobotLoad],
    rate: float,
    seconds: float,
    restart_at_s: float | None,
    server: LocalServer,
    token: str,
    estop_ms: list[float],
) -> dict[str, float]:
    stops = [asyncio.Event() for _ in loads]
    posted: dict[str, float] = {}  # e-stop command id → when the tablet's POST was sent
    seen: dict[str, float] = {}

    def on_command(cmd: Command) -> CommandAckBody:
        seen.setdefault(cmd.id, time.perf_counter())
        return CommandAckBody(command_id=cmd.id, state="done")

    clients = [
        LinkClient(
            url,
            ld.robot_id,
            ld.key,
            ld.outbox,
            batch_size=500,
            on_ack=ld.on_ack,
            on_command=on_command if i == 0 else None,
        )
        for i, ld in enumerate(loads)
    ]
    base = url.replace("ws://", "http://") + "/api/v1"

    def press_estop() -> None:
        t = time.perf_counter()
        cmd = request_json(
            f"{base}/robots/{loads[0].robot_id}/estop", b"", {"Authorization": f"Bearer {token}"}
        )
        posted[cmd["id"]] = t

    async def tablet_estops() -> None:  # an agronomist pressing e-stop every ESTOP_EVERY_S
        while True:
            await asyncio.sleep(ESTOP_EVERY_S)
            with contextlib.suppress(OSError):  # the server is restarting: press again later
                await asyncio.to_thread(press_estop)

    presser = asyncio.create_task(tablet_estops())
    tasks = [asyncio.create_task(c.run(s)) for c, s in zip(clients, stops, strict=True)]
    per_tick = rate * TICK_S / len(loads)
    owed = [0.0] * len(loads)
    t0 = time.perf_counter()
    restart_task: asyncio.Task[float] | None = None
    tick = 0

    async def bounce() -> float:  # the robots keep producing while the server is down
        k0 = time.perf_counter()
        await asyncio.to_thread(server.kill)
        await asyncio.to_thread(server.start)
        return time.perf_counter() - k0

    for ld in loads:
        ld.put_s[ld.outbox.put(StatusBody(mode="running", agent_version="bench"))] = t0
        ld.produced += 1
    while (now := time.perf_counter()) - t0 < seconds:
        for i, ld in enumerate(loads):
            owed[i] += per_tick
            n = int(owed[i])
            owed[i] -= n
            if n:
                bodies = [
                    TelemetryBody(
                        run_id=None,
                        distance_along_row_m=tick * 0.025,
                        heading_deg=1.0,
                        distance_ratio=0.5,
                    )
                    for _ in range(n)
                ]
                for seq in ld.outbox.put_many(bodies):  # type: ignore[arg-type]
                    ld.put_s[seq] = now
                ld.produced += n
                clients[i].notify()
        if restart_at_s is not None and now - t0 >= restart_at_s:
            restart_at_s = None
            restart_task = asyncio.create_task(bounce())
        tick += 1
        await asyncio.sleep(max(0.0, t0 + tick * TICK_S - time.perf_counter()))
    produce_s = time.perf_counter() - t0
    presser.cancel()
    restarted_s = await restart_task if restart_task is not None else float("nan")
    deadline = time.perf_counter() + 60
    while any(ld.outbox.depth() for ld in loads) and time.perf_counter() < deadline:
        await asyncio.sleep(0.05)
    drain_s = time.perf_counter() - t0 - produce_s
    for s in stops:
        s.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    estop_ms += [(seen[c] - t) * 1e3 for c, t in posted.items() if c in seen]
    return {
        "produce_s": produce_s,
        "drain_s": drain_s,
        "restart_s": restarted_s,
        "t0": t0,
        "reconnects": float(sum(c.connects for c in clients) - len(clients)),
    }


@dataclass(frozen=True)
class IngestRun:
    """One load run's figures (written as JSON by `cropfollow bench ingest --json`)."""

    robots: int
    offered_per_s: float
    seconds: float
    restart: bool  # the server was killed (SIGKILL) and restarted halfway
    acked_per_s_median: float  # per whole second of the producing window
    acked_per_s_min: float
    acked_per_s_max: float
    overall_per_s: float  # stored messages over producing + draining time
    latency_ms_p50: float  # outbox put → ack (the ack follows the commit: latency to storage)
    latency_ms_p95: float
    latency_ms_p99: float
    tablet_events: int
    login_flood: int  # parallel wrong-password login loops beside the load
    login_answers: dict[str, int]  # HTTP status → how many the flood got ("0": no answer)
    estops: int
    estop_ms_p50: float | None  # tablet POST → the robot's command handler
    estop_ms_p99: float | None
    estop_ms_max: float | None
    estop_ms: list[float]  # every press, in order
    sent: int
    stored: int
    duplicates: int
    lost: int
    produce_s: float
    drain_s: float
    restart_s: float | None  # kill → healthy again (None without a restart; NaN is not JSON)
    reconnects: float

    @property
    def exactly_once(self) -> bool:
        return self.lost == 0 and self.duplicates == 0

    def lines(self) -> list[str]:
        span = self.produce_s + self.drain_s
        lines = [
            f"ingest: {self.robots} robot links on loopback, {self.offered_per_s:.0f} messages/s "
            f"offered for {self.seconds:.0f} s"
            + (
                f", server killed and restarted at {self.seconds / 2:.0f} s (back in "
                f"{self.restart_s:.1f} s)"
                if self.restart and self.restart_s is not None
                else ""
            ),
            f"acked messages/s per second: median {self.acked_per_s_median:.0f}, "
            f"min {self.acked_per_s_min:.0f}, max {self.acked_per_s_max:.0f}; overall "
            f"{self.overall_per_s:.0f}/s over {span:.1f} s (drain after producing {self.drain_s:.1f} s)",
            f"outbox → stored (acked) latency: p50 {self.latency_ms_p50:.1f} ms, "
            f"p95 {self.latency_ms_p95:.1f} ms, p99 {self.latency_ms_p99:.1f} ms",
            f"messages: {self.sent} sent, {self.stored} stored, {self.lost} lost, "
            f"{self.duplicates} duplicated; {int(self.reconnects)} reconnects; "
            f"tablet stream saw {self.tablet_events} events",
        ]
        if self.login_flood:
            got = ", ".join(f"{n} × {code}" for code, n in sorted(self.login_answers.items()))
            lines.append(
                f"login flood: {self.login_flood} parallel wrong-password logins for one user "
                f"beside the load; answers {got or 'none'}"
            )
        if self.estops:
            lines.append(
                f"e-stop, tablet POST → robot's handler, under this load: {self.estops} presses, "
                f"p50 {self.estop_ms_p50:.1f} ms, p99 {self.estop_ms_p99:.1f} ms, "
                f"max {self.estop_ms_max:.1f} ms"
            )
        return lines


@dataclass(frozen=True)
class IngestBench:
    steady: IngestRun
    restart: IngestRun | None  # the same load with the server killed halfway

    @property
    def runs(self) -> dict[str, IngestRun]:
        return {"steady": self.steady} | ({"restart": self.restart} if self.restart else {})

    @property
    def exactly_once(self) -> bool:
        return all(run.exactly_once for run in self.runs.values())

    def lines(self) -> list[str]:
        return [line for run in self.runs.values() for line in run.lines()]

    def to_json(self) -> dict[str, Any]:
        return {name: asdict(run) for name, run in self.runs.items()}


# DESIGN.md, performance targets: e-stop tablet → robot p99 under ingest load and a login flood
ESTOP_TARGET_MS = 200.0


@dataclass(frozen=True)
class FloodComparison:
    """The same load without and with a login flood, in pairs run one after the other, so
    that the machine's drift is shared: e-stop latency of all presses of each condition."""

    login_flood: int
    quiet: list[IngestRun]
    flooded: list[IngestRun]

    @property
    def exactly_once(self) -> bool:
        return all(run.exactly_once for run in self.quiet + self.flooded)

    @staticmethod
    def _pooled(runs: list[IngestRun]) -> np.ndarray:
        return np.array([x for run in runs for x in run.estop_ms])

    def p99_ms(self, flooded: bool) -> float:
        return float(np.percentile(self._pooled(self.flooded if flooded else self.quiet), 99))

    def lines(self) -> list[str]:
        out = [
            f"login flood against e-stops: {len(self.quiet)} pairs of {self.quiet[0].seconds:.0f} s "
            f"runs ({self.quiet[0].robots} robots, {self.quiet[0].offered_per_s:.0f} messages/s), "
            f"without and with {self.login_flood} wrong-password login loops"
        ]
        for name, runs in (("without flood", self.quiet), ("with flood", self.flooded)):
            pooled = self._pooled(runs)
            per_run = [run.estop_ms_p99 for run in runs if run.estop_ms_p99 is not None]
            out.append(
                f"  {name}: {len(pooled)} presses, e-stop p50 {np.percentile(pooled, 50):.1f} ms, "
                f"p99 {np.percentile(pooled, 99):.1f} ms, max {pooled.max():.1f} ms; per-run p99 "
                f"median {np.median(per_run):.1f} ms (min {min(per_run):.1f}, max {max(per_run):.1f})"
            )
        answers: Counter[str] = Counter()
        for run in self.flooded:
            answers.update(run.login_answers)
        got = ", ".join(f"{n} × {code}" for code, n in sorted(answers.items()))
        quiet, flooded = self.p99_ms(False), self.p99_ms(True)
        out.append(
            f"  flood answers: {got}; pooled p99 with / without flood: {flooded / quiet:.2f}; "
            f"target ≤ {ESTOP_TARGET_MS:.0f} ms with the flood: "
            + ("met" if flooded <= ESTOP_TARGET_MS else "NOT met")
        )
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "login_flood": self.login_flood,
            "quiet": [asdict(r) for r in self.quiet],
            "flooded": [asdict(r) for r in self.flooded],
            "estop_ms_p99_quiet": self.p99_ms(False),
            "estop_ms_p99_flooded": self.p99_ms(True),
        }


def bench_login_flood(
    robots: int, rate: float, seconds: float, login_flood: int, pairs: int
) -> FloodComparison:
    """``pairs`` times: the load alone, then the load with ``login_flood`` login loops."""
    if robots < 1 or rate <= 0 or seconds <= 0 or login_flood < 1 or pairs < 1:
        raise ValueError(
            "--robots, --login-flood and --pairs must be at least 1, --rate and --seconds positive"
        )
    quiet, flooded = [], []
    for _ in range(pairs):
        quiet.append(_once(robots, rate, seconds, False, 0))
        flooded.append(_once(robots, rate, seconds, False, login_flood))
    return FloodComparison(login_flood, quiet, flooded)


def bench_ingest(
    robots: int = 20,
    rate: float = 6000.0,
    seconds: float = 20.0,
    restart: bool = True,
    login_flood: int = 0,
) -> IngestBench:
    """A steady run (throughput and latency), then, with ``restart``, the same load with the
    server killed halfway (the exactly-once counts; its latency includes the outage).
    ``login_flood`` parallel wrong-password login loops run beside the load in both."""
    if robots < 1 or rate <= 0 or seconds <= 0 or login_flood < 0:
        raise ValueError(
            "--robots must be at least 1, --rate and --seconds positive, --login-flood ≥ 0"
        )
    steady = _once(robots, rate, seconds, False, login_flood)
    return IngestBench(steady, _once(robots, rate, seconds, True, login_flood) if restart else None)


def _once(robots: int, rate: float, seconds: float, restart: bool, flood: int) -> IngestRun:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        server = LocalServer(root / "fleet.db")
        server.cli(
            "add-user",
            "bench-admin",
            "--role",
            "admin",
            env={"CROPFOLLOW_NEW_PASSWORD": ADMIN_PASSWORD},
        )
        server.start()
        base = f"http://127.0.0.1:{server.port}/api/v1"
        token = request_json(
            f"{base}/auth/token", data=f"username=bench-admin&password={ADMIN_PASSWORD}".encode()
        )["access_token"]
        auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        loads = []
        for i in range(robots):
            r = request_json(f"{base}/robots", json.dumps({"name": f"bench-{i}"}).encode(), auth)
            loads.append(RobotLoad(r["id"], r["key"], Outbox(root / f"outbox-{i}.db")))
        stop_tablet, tablet = threading.Event(), {"events": 0}
        reader = threading.Thread(
            target=_tablet,
            daemon=True,
            args=(
                f"{base}/stream?topics=fleet,telemetry:{loads[0].robot_id}",
                token,
                stop_tablet,
                tablet,
            ),
        )
        reader.start()
        ctx = multiprocessing.get_context("spawn")
        flood_started, flood_stop, flood_out = ctx.Event(), ctx.Event(), ctx.Queue()
        flooder = ctx.Process(
            target=_flood_process,
            args=(base, "bench-admin", flood, flood_started, flood_stop, flood_out),
        )
        if flood:  # under way before the load starts: its start-up is not in the figures
            flooder.start()
            flood_started.wait(START_TIMEOUT_S)
        answers: dict[int, int] = {}
        estop_ms: list[float] = []
        try:
            run = asyncio.run(
                _drive(
                    f"ws://127.0.0.1:{server.port}",
                    loads,
                    rate,
                    seconds,
                    seconds / 2 if restart else None,
                    server,
                    token,
                    estop_ms,
                )
            )
        finally:
            stop_tablet.set()
            if flood:
                flood_stop.set()
                answers = flood_out.get(timeout=60)
                flooder.join(timeout=10)
            server.stop()
        storage = _check_storage(server.db, loads)
        for ld in loads:
            ld.outbox.close()
    lat_ms = np.array([x for ld in loads for x in ld.latencies_s]) * 1e3
    t0 = run["t0"]
    span = run["produce_s"] + run["drain_s"]
    per_s = np.zeros(int(np.ceil(span)) + 1)
    for ld in loads:
        for t, n in ld.ack_times:
            per_s[min(int(t - t0), len(per_s) - 1)] += n
    full = per_s[: int(run["produce_s"])]  # whole seconds of the producing window
    return IngestRun(
        robots=robots,
        offered_per_s=rate,
        seconds=seconds,
        restart=restart,
        acked_per_s_median=float(np.median(full)),
        acked_per_s_min=float(full.min()),
        acked_per_s_max=float(full.max()),
        overall_per_s=storage["stored"] / span,
        latency_ms_p50=float(np.percentile(lat_ms, 50)),
        latency_ms_p95=float(np.percentile(lat_ms, 95)),
        latency_ms_p99=float(np.percentile(lat_ms, 99)),
        tablet_events=tablet["events"],
        login_flood=flood,
        login_answers={str(code): n for code, n in sorted(answers.items())},
        estops=len(estop_ms),
        estop_ms_p50=float(np.percentile(estop_ms, 50)) if estop_ms else None,
        estop_ms_p99=float(np.percentile(estop_ms, 99)) if estop_ms else None,
        estop_ms_max=float(max(estop_ms)) if estop_ms else None,
        estop_ms=[round(x, 2) for x in estop_ms],
        sent=storage["sent"],
        stored=storage["stored"],
        duplicates=storage["duplicates"],
        lost=storage["lost"],
        produce_s=run["produce_s"],
        drain_s=run["drain_s"],
        restart_s=run["restart_s"] if restart else None,
        reconnects=run["reconnects"],
    )
