"""The updater wired into the robot: deploy commands reach it, its states go into the outbox
as update_state messages, and a candidate in shadow sees the live frames without steering."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np
import pytest

from cropfollow.messages import Command, DeployModelArgs, StatusBody, UpdateStateBody
from cropfollow.modelpack import sha256_hex, write_keypair
from robot_agent.fleet import FleetReporter
from robot_agent.hardware import CameraFrame
from robot_agent.link import Outbox
from robot_agent.ota import FleetUpdater
from robot_agent.shadow import ShadowThresholds
from tests.robot_agent.updater.ota_fixtures import make_package

NOW = datetime(2026, 12, 16, 10, 0, tzinfo=UTC)


def _server(packages: dict[str, bytes]) -> httpx.MockTransport:
    def answer(request: httpx.Request) -> httpx.Response:
        version = request.url.path.split("/")[-2]
        data = packages.get(version)
        if data is None:
            return httpx.Response(404)
        headers = {"ETag": f'"{sha256_hex(data)}"', "Content-Length": str(len(data))}
        return httpx.Response(200, stream=httpx.ByteStream(data), headers=headers)

    return httpx.MockTransport(answer)


def _deploy(data: bytes, version: str, generation: int) -> Command:
    args = DeployModelArgs(
        version=version,
        sha256=sha256_hex(data),
        bytes=len(data),
        url=f"/api/v1/models/{version}/download",
        rollout_id=3,
        generation=generation,
    )
    return Command(id=f"c{generation}", name="deploy_model", args=args.model_dump(), issued_utc=NOW)


@pytest.fixture
def robot(tmp_path: Path):  # type: ignore[no-untyped-def]
    key, _pub = write_keypair(tmp_path / "keys", "signing")
    first = tmp_path / "v1.cfpkg"
    first.write_bytes(make_package(key, "v1"))
    second = make_package(key, "v2")
    reporter = FleetReporter(Outbox(tmp_path / "outbox.db"), None, "test")
    ota = FleetUpdater(
        reporter,
        tmp_path / "updater",
        "http://server",
        "robot-key",
        [key.with_suffix(".pub")],
        first,
        # the flow, not this machine's timing: six frames' inference times on a shared CPU
        # judged the same network 4x slower than itself once (latency verdicts are tested
        # with given times in test_shadow.py)
        shadow=ShadowThresholds(
            min_frames=5, min_distance_m=0.0, max_p95_latency_ms=1e6, max_latency_ratio=1e6
        ),
        transport=_server({"v2": second}),
    )
    yield reporter, ota, second
    ota.close()


def _states(reporter: FleetReporter) -> list[UpdateStateBody]:
    return [
        e.body for e in reporter.outbox.pending(0, 10_000) if isinstance(e.body, UpdateStateBody)
    ]


def _step_until(ota: FleetUpdater, state: str, steps: int = 200) -> None:
    for _ in range(steps):
        if ota.step(force=True) == state:
            return
        ota.updater.wait_worker(10)
    raise AssertionError(
        f"never reached {state}; at {ota.updater.state}: {ota.updater.record.detail}"
    )


def test_a_robot_without_an_updater_refuses_a_deploy_with_the_reason(tmp_path: Path) -> None:
    reporter = FleetReporter(Outbox(tmp_path / "o.db"), "v1", "test")
    ack = reporter.handle(_deploy(b"x", "v2", 1))
    assert ack.state == "rejected" and "no model updater" in ack.detail


def test_a_deploy_reaches_shadow_and_each_state_goes_into_the_outbox(robot) -> None:  # type: ignore[no-untyped-def]
    reporter, ota, second = robot
    assert reporter.model_version == "v1"  # the adopted first model is the active one
    ack = reporter.handle(_deploy(second, "v2", 1))
    assert ack.state == "done", ack.detail
    _step_until(ota, "shadow")
    sent = _states(reporter)
    order = [s.state for s in sent]
    for state in ("offered", "downloading", "downloaded", "verifying", "staged", "self_test"):
        assert state in order, (state, order)
    assert order.index("downloading") < order.index("verifying") < order.index("self_test")
    assert {s.version for s in sent} == {"v2"}
    assert all(s.command_id == "c1" and s.generation == 1 and s.rollout_id == 3 for s in sent)
    assert all(s.previous_version == "v1" for s in sent)
    assert sent[-1].bytes_total == len(second)
    assert ota.live.shadow is not None  # the candidate now sees live frames


def test_bad_deploy_arguments_are_refused_with_what_was_wrong(robot) -> None:  # type: ignore[no-untyped-def]
    reporter, _ota, _second = robot
    cmd = Command(id="c9", name="deploy_model", args={"version": "v2"}, issued_utc=NOW)
    ack = reporter.handle(cmd)
    assert ack.state == "rejected" and "bad deploy_model arguments" in ack.detail


def test_in_shadow_the_active_model_steers_and_the_candidate_is_judged(robot) -> None:  # type: ignore[no-untyped-def]
    reporter, ota, second = robot
    reporter.handle(_deploy(second, "v2", 1))
    _step_until(ota, "shadow")
    perceive = ota.live.perceiver(lambda: None)
    for k in range(6):
        frame = CameraFrame(np.full((240, 320, 3), 40 * k, np.uint8), 0.05 * k, k)
        obs = perceive(frame)
        assert obs.source == "model v1"  # never the candidate's
    assert ota.live.shadow is not None
    judge = ota.live.shadow[1]
    assert judge.frames == 6
    assert judge.verdict().state == "pass", judge.verdict().reason  # the same network
    # idle: activation, then probation; the candidate now steers
    _step_until(ota, "probation")
    assert reporter.model_version == "v2" and ota.live.shadow is None
    assert perceive(CameraFrame(np.zeros((240, 320, 3), np.uint8), 1.0, 9)).source == "model v2"
    # the server hears which model steers before it hears "probation": a run it starts once
    # it shows probation is recorded with the new model
    bodies = [e.body for e in reporter.outbox.pending(0, 10_000)]
    probation = next(
        i for i, b in enumerate(bodies) if isinstance(b, UpdateStateBody) and b.state == "probation"
    )
    assert any(isinstance(b, StatusBody) and b.model_version == "v2" for b in bodies[:probation]), [
        type(b).__name__ for b in bodies
    ]


def test_an_estop_while_activating_keeps_the_active_model(robot) -> None:  # type: ignore[no-untyped-def]
    reporter, ota, second = robot
    reporter.handle(_deploy(second, "v2", 1))
    _step_until(ota, "shadow")
    perceive = ota.live.perceiver(lambda: None)
    for k in range(6):
        perceive(CameraFrame(np.full((240, 320, 3), 30 * k, np.uint8), 0.05 * k, k))
    reporter.handle(Command(id="e1", name="estop", issued_utc=NOW))  # latched: not idle
    for _ in range(5):
        ota.step(force=True)
    assert ota.updater.state == "shadow" and reporter.model_version == "v1"


def test_the_offered_state_is_in_the_outbox_before_the_deploys_ack(robot) -> None:  # type: ignore[no-untyped-def]
    """The server judges a robot that never reported an updater state by its acks: a "done"
    for the deploy while v1 still runs read as a rolled-back install and failed a healthy
    canary in the fleet demo. The link puts the ack after ``handle`` returns, so the
    updater's "offered" must already be in the outbox then, before any updater step."""
    reporter, ota, second = robot
    ack = reporter.handle(_deploy(second, "v2", 1))
    assert ack.state == "done", ack.detail
    (first,) = _states(reporter)
    assert (first.state, first.version, first.generation) == ("offered", "v2", 1)
    assert first.previous_version == "v1" and first.command_id == "c1"
    _step_until(ota, "shadow")
    offered = [s for s in _states(reporter) if s.state == "offered"]
    # the machine's own "offered" says the same (the server keeps one of the two)
    assert all((s.version, s.generation, s.detail) == ("v2", 1, first.detail) for s in offered), (
        offered
    )
    before = len(_states(reporter))
    reporter.handle(_deploy(second, "v2", 1))  # delivered again: the updater holds it
    assert len(_states(reporter)) == before  # nothing claimed before the step says where it is
