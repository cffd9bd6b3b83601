"""A real robot whose safety latches "help" asks a person, holds, and goes on when answered."""

from __future__ import annotations

import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cropfollow.messages import AnswerHelpArgs, Command, HelpRequestBody, StartRunArgs
from robot_agent.link import Outbox
from robot_agent.records import Observation
from tests.robot_agent.test_preview import _Shades
from tests.waiting import until

NOW = datetime(2026, 12, 16, 10, 0, tzinfo=UTC)


class _Wheels:
    def __init__(self, clock: Any) -> None:
        self.clock = clock

    def read_imu(self) -> Any:
        from robot_agent.hardware import ImuSample

        return ImuSample(self.clock.now(), 0.0)

    def read_odometry(self) -> Any:
        from robot_agent.hardware import OdometrySample

        return OdometrySample(self.clock.now(), 0.3, 0.0)

    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        pass

    def stop(self) -> None:
        pass


class _Port:
    def __init__(self, fn: Any) -> None:
        self.read = fn


def _help_requests(box: Outbox) -> list[HelpRequestBody]:
    return [e.body for e in box.pending(0, 10_000) if isinstance(e.body, HelpRequestBody)]


def test_a_help_latch_asks_once_holds_and_resumes_on_the_answer(tmp_path: Path) -> None:
    from robot_agent.agent import AgentConfig, Hardware
    from robot_agent.fleet import FleetReporter
    from robot_agent.hardware import MonotonicClock
    from robot_agent.robot import drive_realtime

    clock = MonotonicClock()
    wheels = _Wheels(clock)
    hw = Hardware(
        _Shades(clock), _Port(wheels.read_imu), _Port(wheels.read_odometry), wheels, clock
    )  # type: ignore[arg-type]
    box = Outbox(tmp_path / "outbox.db")
    reporter = FleetReporter(box, "m1", "test")
    lost = threading.Event()
    lost.set()  # the model says it does not know: σ far above safety's limit

    def perceive(frame: Any) -> Observation:
        sigma = 50.0 if lost.is_set() else 1.0
        return Observation(0.0, 0.5, sigma, 0.02, frame.stamp_s, "test")

    args = StartRunArgs(run_id="r1", field_id=1, row="1", speed_mps=0.5, growth_stage="late")
    reporter.handle(Command(id="c1", name="start_run", args=args.model_dump(), issued_utc=NOW))
    assert reporter.take_run() is not None
    stop = threading.Event()
    runs: list[Any] = []
    worker = threading.Thread(
        target=lambda: runs.append(
            drive_realtime(hw, perceive, AgentConfig(use_imu=False), fleet=reporter, stop=stop)
        ),
        daemon=True,
    )
    worker.start()
    try:
        until(lambda: _help_requests(box), timeout_s=15, what="a help request")
        (asked,) = _help_requests(box)
        assert asked.cause == "safety_help" and asked.run_id == "r1"
        assert "resume" in asked.reason and asked.accepts
        until(lambda: reporter.mode == "help", what="held for help")
        lost.clear()  # the person puts it back; the model sees the row again
        answer = AnswerHelpArgs(help_id=asked.help_id, answer="resume", note="moved it back")
        ack = reporter.handle(
            Command(id="c2", name="answer_help", args=answer.model_dump(), issued_utc=NOW)
        )
        assert ack.state == "done", ack.detail
        until(lambda: reporter.mode == "running", timeout_s=15, what="driving again")
        assert len(_help_requests(box)) == 1  # one latch, one request
    finally:
        stop.set()
        worker.join(10)
    (run,) = runs
    assert run.outcome.end_reason == "stopped"
