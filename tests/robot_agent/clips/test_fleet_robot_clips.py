"""The simulated fleet robot with ``clips_dir`` against a live fleet server, end to end: a
capture from the tablet is acknowledged, an e-stop ends the run, and the one clip holding
both is on the robot's disk, tagged with the run the server started (its id, field, row and
stage) and the robot's id; the run over, it goes up and the server lists it."""

from __future__ import annotations

import threading
from pathlib import Path

import httpx

from robot_agent.clips.clipfile import read_clip
from robot_agent.clips.store import ClipStore
from sim.fleet_robot import SimRobotSpec, serve
from tests.fleet import Fleet, LiveServer
from tests.waiting import until

RUN_S = 60.0


def test_a_capture_and_an_estop_from_the_tablet_leave_a_tagged_clip_that_goes_up(
    fleet: Fleet, tmp_path: Path
) -> None:
    clips = tmp_path / "clips"
    with LiveServer(fleet.settings) as server:
        stop = threading.Event()
        spec = SimRobotSpec(
            server.http,
            fleet.robot_id,
            fleet.robot_key,
            tmp_path / "outbox.db",
            row_length_m=8.0,
            clips_dir=clips,
        )
        t = threading.Thread(target=serve, args=(spec, stop, lambda m: None), daemon=True)
        t.start()
        try:
            api, agro = f"{server.http}/api/v1", fleet.auth("agronomist")
            viewer = fleet.auth("viewer")
            until(
                lambda: httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()[
                    "model_version"
                ],
                timeout_s=RUN_S,
            )
            field = httpx.post(
                f"{api}/fields",
                headers=agro,
                json={"name": "f", "crop": "corn", "row_spacing_m": 0.76},
            ).json()
            run = httpx.post(
                f"{api}/robots/{fleet.robot_id}/runs",
                headers=agro,
                json={
                    "field_id": field["id"],
                    "row": "4",
                    "speed_mps": 0.2,
                    "growth_stage": "late",
                },
            ).json()
            until(
                lambda: (
                    httpx.get(
                        f"{api}/robots/{fleet.robot_id}/telemetry?run_id={run['id']}",
                        headers=viewer,
                    ).json()["total"]
                    > 3
                ),
                timeout_s=RUN_S,
            )
            cap = httpx.post(f"{api}/robots/{fleet.robot_id}/capture", headers=agro)
            assert cap.status_code == 201, cap.text
            acked = until(
                lambda: (
                    (c := httpx.get(f"{api}/commands/{cap.json()['id']}", headers=viewer).json())[
                        "state"
                    ]
                    == "done"
                    and c
                ),
                timeout_s=RUN_S,
            )
            assert acked["detail"].startswith("keeping a clip")
            httpx.post(f"{api}/robots/{fleet.robot_id}/estop", headers=agro)
            (path,) = until(
                lambda: list(clips.glob("*.cfclip")), timeout_s=RUN_S, what="a clip on disk"
            )
            sha = path.name.removesuffix(".cfclip")
            listed = until(
                lambda: (
                    (r := httpx.get(f"{api}/clips/{sha}", headers=viewer)).status_code == 200
                    and r.json()
                ),
                timeout_s=RUN_S,
                what="the clip uploaded and listed",
            )
            assert listed["trigger"] == "estop"
            # listed from the clip's first request on; the robot marks it sent when the
            # server's answer to its last bytes reaches it (waited for here on the server's
            # side: a ClipStore opened on the robot's folder now would write its index too)
            until(
                lambda: httpx.get(f"{api}/clips/{sha}", headers=viewer).json()["state"] == "stored",
                timeout_s=RUN_S,
                what="the whole clip stored",
            )
        finally:
            stop.set()
            t.join(30)
    (entry,) = ClipStore(clips).entries()
    meta, _ = read_clip(clips / f"{entry.sha256}.cfclip")
    assert meta.trigger == "estop" and meta.robot_id == fleet.robot_id
    assert [t.trigger for t in meta.triggers] == ["capture", "estop"]
    assert ClipStore(clips).get(entry.sha256).uploaded  # type: ignore[union-attr]
    assert meta.run_id == run["id"] and meta.tags.field_id == field["id"]
    assert meta.tags.row == "4" and meta.tags.growth_stage == "late"
    assert meta.tags.model_version is not None and meta.tags.model_version.endswith("+noise-model")
    assert meta.frames[-1].safety in ("nominal", "estop") and len(meta.frames) > 3
