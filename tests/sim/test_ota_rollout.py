"""A rollout end to end on a simulated robot with the real agent and the real updater: the
server sends the deploy, the robot downloads, verifies and self-tests the package, runs it in
shadow beside its model on one row's live frames, activates it between rows, watches it on
probation on the next row and commits; the rollout completes and the robot reports the new
version. Both packages hold the shipped network (the wiring is under test here; the checks'
own thresholds have their own tests)."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from cropfollow.modelpack import load_private_key, load_public_key, open_package, pack
from robot_agent.probation import ProbationConfig
from robot_agent.shadow import ShadowThresholds
from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL
from sim.fleet_robot import SimRobotSpec, serve
from tests.fleet import Fleet, LiveServer
from tests.waiting import until
from training.packaging import make_test_vectors

RUN_S = 120.0  # a row of 6 m with the model (and a candidate beside it) on two busy cores
OCTET = {"Content-Type": "application/octet-stream"}


def repack_shipped(signing_key: Path, version: str) -> bytes:
    """The shipped networks (the main one and the one-row one, with its vectors) under a test
    version, signed by the test's key, with new vectors for the main network."""
    shipped = open_package(DEFAULT_MODEL, [load_public_key(DEFAULT_KEY)])
    m = shipped.manifest
    fields: dict[str, Any] = m.model_dump(exclude={"files", "signer", "test_vectors"})
    fields["version"] = version
    network = shipped.network_bytes()
    session = ort.InferenceSession(network, providers=["CPUExecutionProvider"])
    frames = np.random.default_rng(0).integers(0, 256, (6, 120, 160, 3), dtype=np.uint8)
    fields["test_vectors"] = make_test_vectors(session, fields, frames).model_dump()
    return pack(fields, dict(shipped.files), load_private_key(signing_key))


def _updater(api: str, robot_id: int, viewer: dict) -> dict:
    return httpx.get(f"{api}/robots/{robot_id}/updater", headers=viewer).json()


def _state(api: str, robot_id: int, viewer: dict) -> str | None:
    latest = _updater(api, robot_id, viewer)["latest"]
    return None if latest is None else latest["state"]


def _row(api: str, agro: dict, viewer: dict, robot_id: int, field_id: int, row: str) -> dict:
    run = httpx.post(
        f"{api}/robots/{robot_id}/runs",
        headers=agro,
        json={"field_id": field_id, "row": row, "speed_mps": 0.8, "growth_stage": "early"},
    ).json()
    return until(
        lambda: (
            (r := httpx.get(f"{api}/runs/{run['id']}", headers=viewer).json())["end_reason"] and r
        ),
        timeout_s=RUN_S,
        what=f"row {row} driven",
    )


@pytest.mark.slow  # two rows with the model and a candidate beside it: ~80 s on two cores
def test_a_rollout_ends_with_the_new_model_steering_after_shadow_and_probation(
    fleet: Fleet, tmp_path: Path
) -> None:
    first = tmp_path / "t-1.cfpkg"
    first.write_bytes(repack_shipped(fleet.signing_key, "t-1"))
    admin, agro, viewer = fleet.auth("admin"), fleet.auth("agronomist"), fleet.auth("viewer")
    with LiveServer(fleet.settings) as server:
        api = f"{server.http}/api/v1"
        for version, data in (
            ("t-1", first.read_bytes()),
            ("t-2", repack_shipped(fleet.signing_key, "t-2")),
        ):
            up = httpx.post(f"{api}/models", content=data, headers={**admin, **OCTET})
            assert up.status_code == 201, (version, up.text)
        stop = threading.Event()
        spec = SimRobotSpec(
            server.http,
            fleet.robot_id,
            fleet.robot_key,
            tmp_path / "outbox.db",
            perception="model",
            model_path=first,
            key_paths=(fleet.signing_key.with_suffix(".pub"),),
            row_length_m=6.0,
            updater_dir=tmp_path / "updater",
            shadow=ShadowThresholds(min_frames=20, min_distance_m=2.0),
            probation=ProbationConfig(min_distance_m=3.0, min_duration_s=2.0, window_frames=20),
        )
        robot = threading.Thread(target=serve, args=(spec, stop, lambda m: None), daemon=True)
        robot.start()
        try:
            until(
                lambda: (
                    httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()[
                        "model_version"
                    ]
                    == "t-1"
                ),
                timeout_s=RUN_S,
                what="the robot online on t-1",
            )
            made = httpx.post(
                f"{api}/rollouts",
                headers=admin,
                json={"version": "t-2", "stages": [[fleet.robot_id]], "max_failures": 0},
            )
            assert made.status_code == 201, made.text
            rollout = made.json()["id"]
            # downloaded, verified and self-tested while idle; shadow waits for live frames
            until(
                lambda: _state(api, fleet.robot_id, viewer) == "shadow",
                timeout_s=RUN_S,
                what="the candidate in shadow",
            )
            field = httpx.post(
                f"{api}/fields",
                headers=agro,
                json={"name": "north", "crop": "corn", "row_spacing_m": 0.76},
            ).json()
            shadowed = _row(api, agro, viewer, fleet.robot_id, field["id"], "1")
            assert shadowed["end_reason"] == "completed"
            assert shadowed["model_version"] == "t-1"  # the candidate never steered
            until(
                lambda: _state(api, fleet.robot_id, viewer) == "probation",
                timeout_s=RUN_S,
                what="activated between rows",
            )
            watched = _row(api, agro, viewer, fleet.robot_id, field["id"], "2")
            assert watched["end_reason"] == "completed"
            until(
                lambda: _state(api, fleet.robot_id, viewer) == "committed",
                timeout_s=RUN_S,
                what="committed after probation",
            )
        finally:
            stop.set()
            robot.join(30)
        states = [h["state"] for h in reversed(_updater(api, fleet.robot_id, viewer)["history"])]
        for s in ("downloading", "verifying", "self_test", "shadow", "activating", "probation"):
            assert s in states, (s, states)
        assert states[-1] == "committed"
        shown = httpx.get(f"{api}/rollouts/{rollout}", headers=admin).json()
        assert shown["state"] == "completed", shown
        me = httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()
        assert me["model_version"] == "t-2"
