"""`cropfollow sim fleet-demo`: the whole system on one machine.

A fleet server process on a SQLite file, ROBOTS simulated robots connected to it over the
robot link, and an agronomist (this script, through the HTTP API) who adds a field and starts
rows on every robot, alternating early and late season. The robots drive them with the real
agent in the simulator and report as real ones do; at the end the server's metres per
intervention by robot, growth stage and model version are printed and written to
OUT/fleet-metrics.json, and the database is left in OUT/fleet.db to browse with
`cropfollow server run --db OUT/fleet.db`.
"""

from __future__ import annotations

import json
import math
import secrets
import shutil
import signal
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cropfollow_tools import demo_rollout
from cropfollow_tools.demo_rollout import DemoRollout
from cropfollow_tools.local_server import LocalServer, request_json
from robot_agent.estimator import LANE_WIDTH_M
from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL
from sim.fleet_robot import SimRobotSpec, serve

ADMIN = "demo-admin"
ADMIN_PASSWORD = "demo-password-1"  # a local demo database; say so when printing it
RUN_TIMEOUT_S = 600.0
# The demo's other accounts (one per role): local demo passwords, printed with the URL.
DEMO_ACCOUNTS = {
    "admin": (ADMIN, ADMIN_PASSWORD),
    "agronomist": ("demo-agronomist", "demo-password-2"),
    "viewer": ("demo-viewer", "demo-password-3"),
}
# Where the demo field lies (central Illinois, corn country); only the schematic's shape
# depends on it. Metres to degrees: 111 320 m per degree of latitude (WGS84, mean).
FIELD_ORIGIN_LON_LAT = (-88.2, 40.1)
M_PER_DEG_LAT = 111_320.0


class Api:
    """The fleet server's REST API as a person's client: JSON in and out, bearer token."""

    def __init__(self, base_url: str, token: str | None = None) -> None:
        self.base = base_url.rstrip("/") + "/api/v1"
        self.token = token

    def login(self, name: str, password: str) -> str:
        form = urllib.parse.urlencode({"username": name, "password": password}).encode()
        self.token = request_json(f"{self.base}/auth/token", form)["access_token"]
        return self.token

    def _headers(self) -> dict[str, str]:
        auth = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        return {**auth, "Content-Type": "application/json"}

    def get(self, path: str) -> Any:
        return request_json(f"{self.base}{path}", None, self._headers())

    def post(self, path: str, body: dict[str, Any] | None = None) -> Any:
        return request_json(f"{self.base}{path}", json.dumps(body or {}).encode(), self._headers())

    def put(self, path: str, body: dict[str, Any]) -> Any:
        req = urllib.request.Request(
            f"{self.base}{path}", json.dumps(body).encode(), self._headers(), method="PUT"
        )
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read())

    def upload(self, path: str, data: bytes) -> Any:
        headers = {**self._headers(), "Content-Type": "application/octet-stream"}
        return request_json(f"{self.base}{path}", data, headers)


def rows_geojson(rows: int, length_m: float, spacing_m: float = LANE_WIDTH_M) -> dict[str, Any]:
    """A field's rows as a GeoJSON FeatureCollection: ROWS parallel LineStrings LENGTH_M long,
    SPACING_M apart, running north, each with properties ``{"row": "1"…, "length_m"}``."""
    lon0, lat0 = FIELD_ORIGIN_LON_LAT
    m_per_deg_lon = M_PER_DEG_LAT * math.cos(math.radians(lat0))
    features = []
    for i in range(rows):
        lon = lon0 + i * spacing_m / m_per_deg_lon
        line = [[lon, lat0], [lon, lat0 + length_m / M_PER_DEG_LAT]]
        features.append(
            {
                "type": "Feature",
                "properties": {"row": str(i + 1), "length_m": length_m},
                "geometry": {"type": "LineString", "coordinates": line},
            }
        )
    return {"type": "FeatureCollection", "features": features}


@dataclass(frozen=True)
class Seeded:
    """What ``seed`` made: the field, and each robot's id and key."""

    field_id: int
    robots: dict[str, tuple[int, str]]  # name → (id, key)


def seed(
    api: Api,
    accounts: dict[str, tuple[str, str]],
    robot_names: list[str],
    rows: int,
    row_length_m: float,
    field_name: str = "demo-north",
) -> Seeded:
    """Through an admin's ``api``: the accounts not yet there (role → (name, password)), a
    corn field of ROWS rows, and the robots (registered; their keys returned once)."""
    have = {u["name"] for u in api.get("/users?limit=100")["items"]}
    for role, (name, password) in accounts.items():
        if name not in have:
            api.post("/users", {"name": name, "role": role, "password": password})
    field = api.post(
        "/fields",
        {
            "name": field_name,
            "crop": "corn",
            "row_spacing_m": LANE_WIDTH_M,
            "rows_geojson": rows_geojson(rows, row_length_m),
        },
    )
    robots = {}
    for name in robot_names:
        r = api.post("/robots", {"name": name})
        robots[name] = (r["id"], r["key"])
    return Seeded(field["id"], robots)


REPORT_TIMEOUT_S = 60.0  # simulated robots connect and report within seconds


def wait_for_robots(api: Api, ids: list[int]) -> None:
    """Until every robot has reported its model (it is connected and serving)."""
    deadline = time.monotonic() + REPORT_TIMEOUT_S
    while not all(api.get(f"/robots/{i}")["model_version"] for i in ids):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the simulated robots did not report in {REPORT_TIMEOUT_S:.0f} s")
        time.sleep(0.2)


def _fmt(g: dict[str, Any]) -> str:
    head = f"{g['distance_m']:7.1f} m, {g['interventions']:3d} interventions: "
    if g["m_per_intervention"] is None:
        low = "–" if g["ci95_low_m"] is None else f"≥ {g['ci95_low_m']:.1f}"
        return head + f"{low} m per intervention (95%, {g['interval']})"
    return head + (
        f"{g['m_per_intervention']:.1f} m per intervention (95% "
        f"{g['ci95_low_m']:.1f} – {g['ci95_high_m']:.1f}, {g['interval']})"
    )


def fleet_demo(
    out: Path,
    robots: int = 2,
    runs_per_robot: int = 2,
    row_length_m: float = 30.0,
    perception: str = "noise",
    speed_mps: float = 0.8,
    rollout: DemoRollout | None = None,
    log=print,  # type: ignore[no-untyped-def]
) -> dict[str, Any]:
    """The demo; with ROLLOUT, after each robot's RUNS rows ROLLOUT's model is rolled out
    (canary first, then the rest) while the robots drive on, and each robot drives RUNS more
    rows once the rollout has ended. The robots then steer with the model (``perception``
    "model") and run the model updater."""
    out.mkdir(parents=True, exist_ok=True)
    for old in [*out.glob("fleet.db*"), *out.glob("outbox-*.db*")]:
        old.unlink()
    for old in out.glob("updater-*"):
        shutil.rmtree(old)
    keys = [DEFAULT_KEY] if rollout is None else [DEFAULT_KEY, rollout.key]
    server = LocalServer(
        out / "fleet.db",
        env={"CROPFOLLOW_TRUSTED_KEYS": json.dumps([str(k.resolve()) for k in keys])},
    )
    server.cli(
        "add-user", ADMIN, "--role", "admin", env={"CROPFOLLOW_NEW_PASSWORD": ADMIN_PASSWORD}
    )
    server.start()
    stop = threading.Event()
    threads: list[threading.Thread] = []
    try:
        api = Api(server.http)
        api.login(ADMIN, ADMIN_PASSWORD)
        field = api.post(
            "/fields", {"name": "demo-north", "crop": "corn", "row_spacing_m": LANE_WIDTH_M}
        )
        names: dict[int, str] = {}
        for i in range(robots):
            r = api.post("/robots", {"name": f"sim-rover-{i + 1}"})
            names[r["id"]] = r["name"]
            spec = SimRobotSpec(
                server.http,
                r["id"],
                r["key"],
                out / f"outbox-{i + 1}.db",
                perception="model" if rollout is not None else perception,
                key_paths=tuple(keys),
                row_length_m=row_length_m,
                updater_dir=None if rollout is None else out / f"updater-{i + 1}",
                shadow=None if rollout is None else rollout.shadow,
                probation=None if rollout is None else rollout.probation,
            )
            t = threading.Thread(target=serve, args=(spec, stop, lambda m: None), daemon=True)
            t.start()
            threads.append(t)
        ids = list(names)
        wait_for_robots(api, ids)
        rows = _Rows(api, field["id"], ids, speed_mps, log)
        rows.drive_until(lambda i: rows.started[i] >= runs_per_robot)
        if rollout is not None:
            _roll_out(api, rollout, names, rows, runs_per_robot, log)
        metrics = {
            g: api.get(f"/metrics/m-per-intervention?group_by={g}")["groups"]
            for g in ("all", "robot", "growth_stage", "model_version")
        }
    finally:
        stop.set()
        for t in threads:
            t.join(30)
        server.stop()
    (out / "fleet-metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    log("metres per intervention, from the fleet server (simulated field):")
    for group, groups in metrics.items():
        for g in groups:
            log(f"  {group:>13} {g[group]!s:<22} {_fmt(g)}")
    log(
        f"database: {out / 'fleet.db'} (browse: CROPFOLLOW_DEV_MODE=1 cropfollow server run "
        f"--db {out / 'fleet.db'}; log in as {ADMIN} / {ADMIN_PASSWORD}, a local demo account)"
    )
    return metrics


class _Rows:
    """Starts rows on the demo's robots through the API (alternating early and late season,
    a new row number each) and logs each one's end."""

    def __init__(self, api: Api, field_id: int, ids: list[int], speed_mps: float, log) -> None:  # type: ignore[no-untyped-def]
        self.api, self.field_id, self.ids, self.speed_mps, self.log = (
            api, field_id, ids, speed_mps, log
        )  # fmt: skip
        self.started = {i: 0 for i in ids}
        self.current: dict[int, str | None] = {i: None for i in ids}
        # each robot's current row as ``step`` last read it (None: not read yet)
        self.record: dict[int, dict[str, Any] | None] = {i: None for i in ids}

    def step(self, may_start: Callable[[int], bool]) -> None:
        """Log the rows that ended; start one on each idle robot that MAY_START."""
        for i in self.ids:
            if self.current[i]:
                run = self.record[i] = self.api.get(f"/runs/{self.current[i]}")
                if not run["end_reason"]:
                    continue
                self.log(
                    f"robot {i}: row {run['row']} ({run['growth_stage']}, {run['model_version']}) "
                    f"{run['end_reason']} after {run['distance_m']:.1f} m, "
                    f"{run['interventions']} intervention(s)"
                )
                self.current[i] = None
            if may_start(i):
                stage = ("early", "late")[self.started[i] % 2]
                run = self.api.post(
                    f"/robots/{i}/runs",
                    {
                        "field_id": self.field_id,
                        "row": str(100 * i + self.started[i] + 1),
                        "speed_mps": self.speed_mps,
                        "growth_stage": stage,
                    },
                )
                self.current[i], self.started[i] = run["id"], self.started[i] + 1
                self.record[i] = None

    def drive_until(self, done: Callable[[int], bool], timeout_s: float | None = None) -> None:
        """Keep starting rows until every robot is DONE and none is on a row."""
        deadline = time.monotonic() + (timeout_s or RUN_TIMEOUT_S * 4)
        while not all(done(i) and not self.current[i] for i in self.ids):
            if time.monotonic() > deadline:
                raise RuntimeError("the demo runs did not finish in time")
            self.step(lambda i: not self.current[i] and not done(i))
            time.sleep(0.2)


def _roll_out(
    api: Api,
    rollout: DemoRollout,
    names: dict[int, str],
    rows: _Rows,
    runs_after: int,
    log,  # type: ignore[no-untyped-def]
) -> None:
    ids = list(names)
    version = api.upload("/models", rollout.package.read_bytes())["version"]
    rid = demo_rollout.start(api.post, version, ids)
    log(
        f"rollout {rid} of {version}: {names[ids[0]]} first (the canary), then the rest; "
        f"shadow {rollout.shadow.min_frames} frames / {rollout.shadow.min_distance_m:g} m and "
        f"probation {rollout.probation.min_distance_m:g} m / {rollout.probation.min_duration_s:g} s "
        "(shortened for the demo's rows)"
    )
    watch = demo_rollout.RolloutWatch(api.get, log, rid)
    ended = demo_rollout.wait_until_final(
        watch, lambda may: rows.step(lambda i: not rows.current[i] and may(i))
    )
    log(f"rollout {rid}: {ended['state']}" + (f" ({ended['detail']})" if ended["detail"] else ""))
    for robot_id, name in names.items():
        robot = api.get(f"/robots/{robot_id}")
        log(
            f"  {name}: {' → '.join(watch.history(robot_id))}; steers with {robot['model_version']}"
        )
    after = dict(rows.started)
    rows.drive_until(lambda i: rows.started[i] >= after[i] + runs_after)


# --serve: the fleet for people to try, until Ctrl-C.
SERVE_ROBOTS = 3
SERVE_ROWS = 16
SERVE_ROW_LENGTH_M = 40.0
SERVE_PACE = 1.0  # real time: a served row takes as long as a robot's (sim.pacing)
ROW_REST_S = 5.0  # a robot that finished a row waits this long before the demo starts the next
POLL_S = 1.0  # how often the demo looks at its robots
SECRET_DISTINCT_CHARS = 32  # app.config wants ≥ 25 distinct characters in the secret


def _fresh_secret() -> str:
    """A random server secret for this demo's database (its tokens and robot keys)."""
    while True:
        s = secrets.token_urlsafe(48)
        if len(set(s)) >= SECRET_DISTINCT_CHARS:
            return s


class _HostServer(LocalServer):
    """LocalServer listening on HOST (0.0.0.0: the farm LAN) instead of loopback only."""

    def __init__(self, db: Path, port: int, env: dict[str, str], host: str) -> None:
        super().__init__(db, port, env)
        self.host = host

    def _spawn(self, args: list[str]) -> Any:
        return super()._spawn([*args, "--host", self.host])


SERVE_OBSTACLE_AT_M = 6.0  # along the first robot's first row


@dataclass(frozen=True)
class ServeOptions:
    robots: int = SERVE_ROBOTS
    rows: int = SERVE_ROWS
    row_length_m: float = SERVE_ROW_LENGTH_M
    speed_mps: float = 0.8
    perception: str = "noise"
    host: str = "127.0.0.1"
    port: int = 8000
    ask_for_help: bool = True  # a robot stops and asks a person at an intervention

    def __post_init__(self) -> None:
        if self.robots < 1:
            raise ValueError(f"--robots must be at least 1, got {self.robots}")
        if self.rows < self.robots:
            raise ValueError(
                f"the field needs a row per robot: {self.rows} rows, {self.robots} robots"
            )
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must lie in 0–65535 (0: any free port), got {self.port}")


class ServedFleet:
    """A fleet server with demo accounts, a field and simulated robots, for people to use
    the tablet app on. Every robot but the last drives rows on its own: each time one
    finishes a row it starts the next after a rest; a run a person stopped or e-stopped is
    left for the person. The last robot waits idle for someone to start a row on it."""

    def __init__(self, out: Path, options: ServeOptions, log=print) -> None:  # type: ignore[no-untyped-def]
        self.out, self.options, self.log = out, options, log
        self.stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._server: LocalServer | None = None
        self.seeded: Seeded | None = None
        self.api: Api | None = None
        self._next_row = 0
        self._ended_at: dict[int, float] = {}  # robot id → when the demo saw its run complete
        self._own_run: dict[int, str | None] = {}  # robot id → the run the demo started
        self._persons: set[int] = set()  # robots whose run a person ended: theirs now
        self.model_version = ""  # the shipped model, uploaded to the registry at start

    @property
    def url(self) -> str:
        assert self._server is not None, "start() the fleet first"
        return self._server.http

    def start(self) -> None:
        o = self.options
        self.out.mkdir(parents=True, exist_ok=True)
        for old in [*self.out.glob("fleet.db*"), *self.out.glob("outbox-*.db*")]:
            old.unlink()
        env = {
            "CROPFOLLOW_SECRET": _fresh_secret(),
            # the shipped model's signer: its package goes into the registry for rollouts
            "CROPFOLLOW_TRUSTED_KEYS": json.dumps([str(DEFAULT_KEY.resolve())]),
        }
        server = _HostServer(self.out / "fleet.db", o.port, env, o.host)
        server.cli(
            "add-user", ADMIN, "--role", "admin", env={"CROPFOLLOW_NEW_PASSWORD": ADMIN_PASSWORD}
        )
        server.start()
        self._server = server
        self.api = Api(server.http)
        self.api.login(ADMIN, ADMIN_PASSWORD)
        names = [f"sim-rover-{i + 1}" for i in range(o.robots)]
        self.seeded = seed(self.api, DEMO_ACCOUNTS, names, o.rows, o.row_length_m)
        model = self.api.upload("/models", DEFAULT_MODEL.read_bytes())
        self.model_version = model["version"]
        self.api.put("/aliases/stable", {"version": self.model_version})
        for i, name in enumerate(names):
            robot_id, key = self.seeded.robots[name]
            # the robot that waits for a person steers with the shipped model itself and runs
            # the model updater, so a rollout started on the tablet reaches a real updater
            ota = i == len(names) - 1 and len(names) > 1
            spec = SimRobotSpec(
                server.http,
                robot_id,
                key,
                self.out / f"outbox-{i + 1}.db",
                perception="model" if ota else o.perception,
                updater_dir=self.out / f"updater-{i + 1}" if ota else None,
                row_length_m=o.row_length_m,
                battery_pct=100.0 - 9.0 * i,  # a little different on each card
                ask_for_help=o.ask_for_help,
                # the first robot's first row: a scripted fallen stalk, so a help request
                # comes within seconds (real ones come about once in 2 km with the error model)
                obstacle_first_run_at_m=SERVE_OBSTACLE_AT_M if i == 0 and o.ask_for_help else None,
                pace=SERVE_PACE,  # people watch these rows on the tablet
            )
            t = threading.Thread(
                target=serve, args=(spec, self.stop, lambda m: None), name=name, daemon=True
            )
            t.start()
            self._threads.append(t)
        wait_for_robots(self.api, self.robot_ids)
        self._own_run = {i: None for i in self.driving_ids}

    @property
    def robot_ids(self) -> list[int]:
        assert self.seeded is not None, "start() the fleet first"
        return [robot_id for robot_id, _key in self.seeded.robots.values()]

    @property
    def driving_ids(self) -> list[int]:
        """The robots the demo keeps driving (all but the last, which waits for a person)."""
        ids = self.robot_ids
        return ids[:-1] if len(ids) > 1 else ids

    def tick(self) -> None:
        """Start the next row on every robot of the demo's that finished its last one."""
        assert self.api is not None and self.seeded is not None
        now = time.monotonic()
        for robot_id in self.driving_ids:
            r = self.api.get(f"/robots/{robot_id}")
            own = self._own_run[robot_id]
            if own is not None:
                run = self.api.get(f"/runs/{own}")
                if not run["end_reason"]:
                    continue
                self.log(
                    f"{r['name']}: row {run['row']} {run['end_reason']} after "
                    f"{run['distance_m']:.1f} m, {run['interventions']} intervention(s)"
                )
                self._own_run[robot_id] = None
                if run["end_reason"] != "completed":
                    self._persons.add(robot_id)  # a person stopped it: theirs from now on
                    continue
                self._ended_at[robot_id] = now
            if robot_id in self._persons or now - self._ended_at.get(robot_id, -1e9) < ROW_REST_S:
                continue
            if r["mode"] != "idle" or r["estop"] or r["run_id"] or r["link"] != "online":
                continue
            row = str(self._next_row % self.options.rows + 1)
            self._next_row += 1
            stage = ("early", "late")[self._next_row % 2]
            run = self.api.post(
                f"/robots/{robot_id}/runs",
                {
                    "field_id": self.seeded.field_id,
                    "row": row,
                    "speed_mps": self.options.speed_mps,
                    "growth_stage": stage,
                },
            )
            self._own_run[robot_id] = run["id"]
            self._ended_at.pop(robot_id, None)

    def start_rollout(self, robot_ids: list[int]) -> int:
        """A rollout of the registry's model to ROBOT_IDS, one stage; its id. (The sim
        robots refuse deploy_model: the agent has no over-the-air updater yet.)"""
        assert self.api is not None
        body = {"version": self.model_version, "stages": [robot_ids], "max_failures": 0}
        return int(self.api.post("/rollouts", body)["id"])

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(30)
        if self._server is not None:
            self._server.stop()

    def __enter__(self) -> ServedFleet:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def banner(self) -> str:
        o = self.options
        lan = (
            " (on the farm LAN: this machine's address, port "
            f"{urllib.parse.urlsplit(self.url).port})"
            if o.host != "127.0.0.1"
            else ""
        )
        width = max(len(name) for name, _ in DEMO_ACCOUNTS.values())
        logins = "\n".join(
            f"  {role:<10} {name:<{width}}  {password}"
            for role, (name, password) in DEMO_ACCOUNTS.items()
        )
        assert self.seeded is not None
        names = list(self.seeded.robots)
        driving = ", ".join(names[:-1]) if len(names) > 1 else names[0]
        return (
            f"the tablet app: {self.url}/{lan}\n"
            f"demo logins (a local demo database in {self.out}; not for a real farm):\n{logins}\n"
            f"{driving} drive rows of field 'demo-north' on their own"
            + (f"; {names[-1]} waits for you to start a row" if len(names) > 1 else "")
            + ". Ctrl-C stops the demo."
        )


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def serve_demo(out: Path, options: ServeOptions, log=print) -> None:  # type: ignore[no-untyped-def]
    """`cropfollow sim fleet-demo --serve`: the fleet until Ctrl-C (or SIGTERM)."""
    # SIGTERM (a service manager, `kill`) ends it as Ctrl-C does: the server process too
    signal.signal(signal.SIGTERM, _interrupt)
    with ServedFleet(out, options, log) as fleet:
        log(fleet.banner())
        try:
            while True:
                fleet.tick()
                time.sleep(POLL_S)
        except KeyboardInterrupt:
            log("stopping the demo fleet…")
