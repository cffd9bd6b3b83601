"""Clips from simulated runs (sim.closed_loop.run_loop with a ClipTap): an intervention
leaves a valid clip on disk, the run is the same with or without clips, a person's
capture_clip and an e-stop from the fleet make one merged clip with the run's tags, and the
scripted obstacle's help request makes a clip with its cause."""

from __future__ import annotations

import json
import threading
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest

from cropfollow.camera import Camera
from cropfollow.messages import Command, EventBody, HelpRequestBody
from robot_agent.clips.clipfile import ClipMeta, read_clip
from robot_agent.clips.keeper import ClipKeeper
from robot_agent.clips.recorder import AFTER_S, BEFORE_S
from robot_agent.fleet import FleetReporter
from robot_agent.link import Outbox
from sim.closed_loop import LoopSpec, run_loop
from sim.noise_perception import ErrorComponent
from sim.scenario import load_scenario
from tests.waiting import until

RUN_S = 90.0  # the longest a run with a person answering may take here, loaded


def _blind_metrics(tmp_path: Path) -> Path:
    """Perception errors of ~30° and half a lane (tests/sim/test_help_loop's blind robot):
    safety stops it within seconds and it stalls, an intervention."""
    h, d = ErrorComponent(30.0, 0.3), ErrorComponent(0.4, 0.3)
    path = tmp_path / "metrics.json"
    l1 = {
        name: {"median": c.sigma * 0.6745, "p95": c.sigma * 2.2}
        for name, c in (("heading_deg", h), ("distance_ratio", d))
    }
    path.write_text(json.dumps({"model_l1": l1}))
    return path


def _keeper(tmp_path: Path, events: list | None = None) -> ClipKeeper:
    return ClipKeeper(
        tmp_path / "clips",
        robot_id=5,
        intrinsics=None,
        model_version=lambda: "sim-0.2+noise-model",
        on_event=lambda n, lvl, d: (events if events is not None else []).append((n, d)),
        background=False,
    )


def _clips(keeper: ClipKeeper) -> list[ClipMeta]:
    return [read_clip(keeper.store.path(e.sha256))[0] for e in keeper.store.entries()]


def test_an_intervention_in_a_simulated_run_leaves_a_clip_on_disk(tmp_path: Path) -> None:
    keeper = _keeper(tmp_path)
    spec = LoopSpec(
        load_scenario("late-straight"), distance_m=2.0, metrics_path=_blind_metrics(tmp_path)
    )
    result = run_loop(spec, clips=keeper.tap)
    stall = next(iv for iv in result.interventions if iv["cause"] == "stalled")
    (entry,) = keeper.store.entries()
    path = keeper.store.path(entry.sha256)
    meta, jpegs = read_clip(path)  # the name is the sha256, clip.json valid, frames present
    assert meta.trigger == "intervention" and meta.intervention_cause == "stalled"
    assert meta.trigger_stamp_s == pytest.approx(stall["t_s"], abs=0.02)
    # the model was unsure long before it stalled: that trigger joined the intervention's clip
    assert [t.trigger for t in meta.triggers] == ["high_sigma", "intervention"]
    assert (
        meta.robot_id == 5
        and meta.run_id is None
        and meta.tags.model_version == "sim-0.2+noise-model"
    )
    assert meta.tags.distance_m == pytest.approx(stall["s_m"], abs=1e-6)
    stamps = [f.stamp_s for f in meta.frames]
    assert stamps == sorted(stamps) and meta.trigger_stamp_s - stamps[0] <= BEFORE_S + 0.1
    assert stamps[-1] - meta.trigger_stamp_s <= AFTER_S + 0.1
    fps = load_scenario("late-straight").camera.fps
    assert len(stamps) == pytest.approx((stamps[-1] - stamps[0]) * fps + 1, abs=2)  # every frame
    # the error model renders no pixels: the clip rendered the camera's view of each frame
    img = cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (240, 320, 3) and img.std() > 10
    assert Camera.from_dict(meta.camera) == Camera.default()
    assert sum(f.perception is not None for f in meta.frames) >= 0.9 * len(meta.frames)
    assert all(f.perception.sigma_heading_deg > 0 for f in meta.frames if f.perception)
    dist = [f.odometry.distance_m for f in meta.frames]
    assert dist == sorted(dist) and dist[-1] == pytest.approx(stall["s_m"], abs=0.05)
    assert {f.safety for f in meta.frames} >= {"help"}  # safety's latch is in the record
    assert meta.frames[-1].command is not None and meta.frames[-1].command.speed_mps == 0.0


def test_the_run_is_the_same_with_or_without_clips(tmp_path: Path) -> None:
    spec = LoopSpec(
        load_scenario("late-straight"), distance_m=2.0, metrics_path=_blind_metrics(tmp_path)
    )
    plain = run_loop(spec)
    kept = run_loop(spec, clips=_keeper(tmp_path).tap)
    assert kept.trace == plain.trace and kept.interventions == plain.interventions


def _started(fleet: FleetReporter, tap_run: list, run_id: str = "r1") -> None:
    args = {"run_id": run_id, "field_id": 4, "row": "9", "speed_mps": 0.5, "growth_stage": "early"}
    cmd = Command(id="start", name="start_run", args=args, issued_utc=datetime.now(UTC))
    assert fleet.handle(cmd).state == "done"
    order = fleet.take_run()
    assert order is not None
    tap_run.append(order.args)


def _command(name: str) -> Command:
    return Command(id=f"c-{name}", name=name, issued_utc=datetime.now(UTC))  # type: ignore[arg-type]


def test_a_capture_then_an_estop_from_the_fleet_make_one_clip_with_the_runs_tags(
    tmp_path: Path,
) -> None:
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    ack = fleet.handle(_command("capture_clip"))
    assert ack.state == "rejected" and "keeps no clips" in ack.detail
    keeper = _keeper(tmp_path)
    fleet.clips = keeper.tap
    ack = fleet.handle(_command("capture_clip"))
    assert ack.state == "rejected" and "no run in progress" in ack.detail
    runs: list = []
    _started(fleet, runs)
    keeper.tap.run = runs[0]
    ticks = {"n": 0}
    acks = []

    def person() -> None:  # at 3 s of the run a capture, at 6 s an e-stop
        ticks["n"] += 1
        if ticks["n"] == 300:
            acks.append(fleet.handle(_command("capture_clip")))
        if ticks["n"] == 600:
            acks.append(fleet.handle(_command("estop")))

    spec = LoopSpec(load_scenario("early-straight"), system="oracle", distance_m=20.0)
    result = run_loop(spec, fleet=fleet, on_tick=person, clips=keeper.tap)
    assert result.end_reason == "estop"
    assert [a.state for a in acks] == ["done", "done"] and "keeping a clip" in acks[0].detail
    (meta,) = _clips(keeper)
    assert meta.trigger == "estop"  # the most important of the two names the clip
    assert [t.trigger for t in meta.triggers] == ["capture", "estop"]
    assert meta.triggers[0].stamp_s == pytest.approx(3.0, abs=0.02)
    assert "e-stop from the fleet server" in meta.triggers[1].detail
    assert meta.run_id == "r1" and meta.tags.field_id == 4 and meta.tags.row == "9"
    assert meta.tags.growth_stage == "early" and meta.intervention_cause is None
    stamps = [f.stamp_s for f in meta.frames]
    assert stamps[0] == pytest.approx(0.0, abs=0.1) and stamps[-1] == pytest.approx(6.0, abs=0.1)
    # oracle perception: σ small, every frame's result kept
    assert all(
        f.perception is not None and f.perception.sigma_heading_deg == 0.5 for f in meta.frames[1:]
    )
    assert not any(isinstance(e.body, EventBody) for e in outbox.pending())  # nothing evicted


def test_the_scripted_obstacles_help_request_makes_a_clip_with_its_cause(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    keeper = _keeper(tmp_path)
    fleet.clips = keeper.tap
    runs: list = []
    _started(fleet, runs)
    keeper.tap.run = runs[0]

    def person() -> bool:
        reqs = [e.body for e in outbox.pending() if isinstance(e.body, HelpRequestBody)]
        if not reqs or not fleet.waiting_for_help():
            return False
        args = {"help_id": reqs[0].help_id, "answer": "resume", "note": "lifted it"}
        cmd = Command(id="a1", name="answer_help", args=args, issued_utc=datetime.now(UTC))
        return fleet.handle(cmd).state == "done"

    answering = threading.Thread(target=lambda: until(person, timeout_s=RUN_S), daemon=True)
    answering.start()
    spec = LoopSpec(load_scenario("late-straight"), system="oracle", distance_m=2.0)
    result = run_loop(spec, fleet=fleet, ask_for_help=True, obstacle_at_m=0.5, clips=keeper.tap)
    answering.join(RUN_S)
    assert result.end_reason == "completed"
    (meta,) = _clips(keeper)
    assert meta.trigger == "help_request" and meta.intervention_cause == "other"
    assert meta.tags.distance_m == pytest.approx(0.5, abs=0.05) and meta.run_id == "r1"
