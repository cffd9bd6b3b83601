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
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cropfollow_tools.local_server import LocalServer, request_json
from robot_agent.estimator import LANE_WIDTH_M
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
    log=print,  # type: ignore[no-untyped-def]
) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("fleet.db*"):
        old.unlink()
    server = LocalServer(out / "fleet.db")
    server.cli(
        "add-user", ADMIN, "--role", "admin", env={"CROPFOLLOW_NEW_PASSWORD": ADMIN_PASSWORD}
    )
    server.start()
    api = f"http://127.0.0.1:{server.port}/api/v1"
    stop = threading.Event()
    threads: list[threading.Thread] = []
    try:
        form = urllib.parse.urlencode({"username": ADMIN, "password": ADMIN_PASSWORD}).encode()
        token = request_json(f"{api}/auth/token", form)["access_token"]
        auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}

        def post(path: str, body: dict[str, Any]) -> Any:
            return request_json(f"{api}{path}", json.dumps(body).encode(), auth)

        def get(path: str) -> Any:
            return request_json(f"{api}{path}", None, auth)

        field = post(
            "/fields", {"name": "demo-north", "crop": "corn", "row_spacing_m": LANE_WIDTH_M}
        )
        ids = []
        for i in range(robots):
            r = post("/robots", {"name": f"sim-rover-{i + 1}"})
            ids.append(r["id"])
            spec = SimRobotSpec(
                f"http://127.0.0.1:{server.port}",
                r["id"],
                r["key"],
                out / f"outbox-{i + 1}.db",
                perception=perception,
                row_length_m=row_length_m,
                runs=runs_per_robot,
            )
            t = threading.Thread(target=serve, args=(spec, stop, lambda m: None), daemon=True)
            t.start()
            threads.append(t)
        deadline = time.monotonic() + 60
        while not all(get(f"/robots/{i}")["model_version"] for i in ids):
            if time.monotonic() > deadline:
                raise RuntimeError("the simulated robots did not report in 60 s")
            time.sleep(0.1)
        started = {i: 0 for i in ids}
        current: dict[int, str | None] = {i: None for i in ids}
        deadline = time.monotonic() + RUN_TIMEOUT_S * runs_per_robot
        while any(started[i] < runs_per_robot or current[i] for i in ids):
            if time.monotonic() > deadline:
                raise RuntimeError("the demo runs did not finish in time")
            for i in ids:
                if current[i] and get(f"/runs/{current[i]}")["end_reason"]:
                    run = get(f"/runs/{current[i]}")
                    log(
                        f"robot {i}: row {run['row']} ({run['growth_stage']}) {run['end_reason']}"
                        f" after {run['distance_m']:.1f} m, {run['interventions']} intervention(s)"
                    )
                    current[i] = None
                if current[i] is None and started[i] < runs_per_robot:
                    stage = ("early", "late")[started[i] % 2]
                    run = post(
                        f"/robots/{i}/runs",
                        {
                            "field_id": field["id"],
                            "row": str(10 * i + started[i] + 1),
                            "speed_mps": speed_mps,
                            "growth_stage": stage,
                        },
                    )
                    current[i], started[i] = run["id"], started[i] + 1
            time.sleep(0.2)
        metrics = {
            g: get(f"/metrics/m-per-intervention?group_by={g}")["groups"]
            for g in ("all", "robot", "growth_stage", "model_version")
        }
    finally:
        stop.set()
        for t in threads:
            t.join(30)
        server.stop()
    (out / "fleet-metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    log("metres per intervention, from the fleet server (simulated field):")
    for group, rows in metrics.items():
        for g in rows:
            log(f"  {group:>13} {g[group]!s:<22} {_fmt(g)}")
    log(
        f"database: {out / 'fleet.db'} (browse: CROPFOLLOW_DEV_MODE=1 cropfollow server run "
        f"--db {out / 'fleet.db'}; log in as {ADMIN} / {ADMIN_PASSWORD}, a local demo account)"
    )
    return metrics
