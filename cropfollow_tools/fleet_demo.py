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
import threading
import time
import urllib.parse
from pathlib import Path
from typing import Any

from cropfollow_tools.local_server import LocalServer, request_json
from robot_agent.estimator import LANE_WIDTH_M
from sim.fleet_robot import SimRobotSpec, serve

ADMIN = "demo-admin"
ADMIN_PASSWORD = "demo-password-1"  # a local demo database; say so when printing it
RUN_TIMEOUT_S = 600.0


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
