"""A simulated robot working for a live fleet server: an agronomist's run is driven, its
telemetry, interventions and end arrive, and an e-stop from the tablet ends a run."""

from __future__ import annotations

import threading
from pathlib import Path

import httpx
import pytest

from sim.fleet_robot import SimRobotSpec, model_version, serve
from tests.fleet import Fleet, LiveServer
from tests.waiting import until

RUN_S = 60.0  # a simulated robot connects, drives an 8 m row and reports it well within this


@pytest.fixture
def robot(fleet: Fleet, tmp_path: Path):  # type: ignore[no-untyped-def]
    with LiveServer(fleet.settings) as server:
        stop = threading.Event()
        spec = SimRobotSpec(
            server.http, fleet.robot_id, fleet.robot_key, tmp_path / "outbox.db", row_length_m=8.0
        )
        t = threading.Thread(target=serve, args=(spec, stop, lambda m: None), daemon=True)
        t.start()
        yield server
        stop.set()
        t.join(30)


def test_a_run_started_from_the_tablet_is_driven_and_reported(
    fleet: Fleet, robot: LiveServer
) -> None:
    api, agro, viewer = f"{robot.http}/api/v1", fleet.auth("agronomist"), fleet.auth("viewer")
    me = until(
        lambda: (
            (r := httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json())[
                "model_version"
            ]
            and r
        ),
        timeout_s=RUN_S,
    )
    shipped = model_version(SimRobotSpec("http://x", 1, "k", Path("unused")))
    assert shipped.endswith("+noise-model")
    assert me["model_version"] == shipped and me["link"] == "online"
    field = httpx.post(
        f"{api}/fields", headers=agro, json={"name": "north", "crop": "corn", "row_spacing_m": 0.76}
    ).json()
    run = httpx.post(
        f"{api}/robots/{fleet.robot_id}/runs",
        headers=agro,
        json={"field_id": field["id"], "row": "7", "speed_mps": 0.8, "growth_stage": "early"},
    ).json()
    done = until(
        lambda: (
            (r := httpx.get(f"{api}/runs/{run['id']}", headers=viewer).json())["end_reason"] and r
        ),
        timeout_s=RUN_S,
    )
    assert done["end_reason"] == "completed" and done["distance_m"] == pytest.approx(8.0, abs=0.3)
    assert done["model_version"] == shipped
    tel = httpx.get(
        f"{api}/robots/{fleet.robot_id}/telemetry?run_id={run['id']}", headers=viewer
    ).json()
    assert tel["total"] >= 8 / 0.8 * 5 * 0.8  # ~5 Hz of sim time
    cmd = httpx.get(f"{api}/commands/{run['command']['id']}", headers=viewer).json()
    assert cmd["state"] == "done" and cmd["detail"] == "starting row 7"
    (m,) = httpx.get(f"{api}/metrics/m-per-intervention", headers=viewer).json()["groups"]
    assert m["distance_m"] == pytest.approx(done["distance_m"]) and m["runs"] == 1


def test_an_estop_from_the_tablet_ends_the_run(fleet: Fleet, robot: LiveServer) -> None:
    api, agro, viewer = f"{robot.http}/api/v1", fleet.auth("agronomist"), fleet.auth("viewer")
    until(
        lambda: httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()["model_version"],
        timeout_s=RUN_S,
    )
    field = httpx.post(
        f"{api}/fields", headers=agro, json={"name": "f", "crop": "corn", "row_spacing_m": 0.76}
    ).json()
    run = httpx.post(
        f"{api}/robots/{fleet.robot_id}/runs",
        headers=agro,
        json={"field_id": field["id"], "row": "1", "speed_mps": 0.2, "growth_stage": "late"},
    ).json()
    until(
        lambda: (
            httpx.get(
                f"{api}/robots/{fleet.robot_id}/telemetry?run_id={run['id']}", headers=viewer
            ).json()["total"]
            > 0
        ),
        timeout_s=RUN_S,
    )
    httpx.post(f"{api}/robots/{fleet.robot_id}/estop", headers=agro)
    done = until(
        lambda: (
            (r := httpx.get(f"{api}/runs/{run['id']}", headers=viewer).json())["end_reason"] and r
        ),
        timeout_s=RUN_S,
    )
    assert done["end_reason"] == "estop" and done["distance_m"] < 8.0
    robot_now = until(
        lambda: (
            (r := httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json())["estop"] and r
        ),
        timeout_s=RUN_S,
    )
    assert robot_now["mode"] == "estop"
    refused = httpx.post(
        f"{api}/robots/{fleet.robot_id}/runs",
        headers=agro,
        json={"field_id": field["id"], "row": "2", "speed_mps": 0.5, "growth_stage": "late"},
    )
    assert refused.status_code == 409 and "reset the e-stop" in refused.text
