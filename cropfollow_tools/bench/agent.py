"""`cropfollow bench agent`: the agent in real-time mode (perception thread, control loop on
the wall clock) against the simulator stepping at real time in its own thread
(``sim.realtime``); frame capture → motor command latency and the control step."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robot_agent.agent import FramePerceiver
from sim.realtime import run_realtime
from sim.scenario import Scenario
from sim.world import SimWorld

TARGET_P99_MS = 50.0  # DESIGN.md, "Targets": frame → motor command ≤ 50 ms p99


@dataclass(frozen=True)
class AgentBench:
    scenario: str
    perception: str
    seconds: float
    command_latency_ms: list[float]  # each frame that reached a motor command
    control_ms: list[float]  # each control step
    distance_m: float
    interventions: int
    safety_state: str
    physics_overruns: int  # physics steps that finished later than their wall time

    @property
    def command_p99_ms(self) -> float | None:
        v = self.command_latency_ms
        return float(np.percentile(v, 99)) if v else None

    def lines(self) -> list[str]:
        control = np.asarray(self.control_ms) if self.control_ms else np.zeros(1)
        return [
            f"bench agent: {self.scenario}, {self.perception} perception, real-time mode for "
            f"{self.seconds:g} s (threads, wall clock; physics at 100 Hz in its own thread)",
            latency_summary(self.command_latency_ms) + f" (target p99 ≤ {TARGET_P99_MS:.0f} ms)",
            f"control step: p50 {np.median(control):.2f} ms, p99 {np.percentile(control, 99):.2f} ms "
            f"over {len(self.control_ms)} steps",
            f"drove {self.distance_m:.1f} m, {self.interventions} interventions, safety "
            f"{self.safety_state}; physics steps late: {self.physics_overruns}",
        ]


def latency_summary(ms: list[float]) -> str:
    if not ms:
        return "no frame reached a motor command"
    v = np.asarray(ms)
    return (
        f"frame → motor command: p50 {np.median(v):.1f} ms, p99 {np.percentile(v, 99):.1f} ms, "
        f"max {v.max():.1f} ms over {len(v)} frames"
    )


def bench_agent(
    scenario: Scenario,
    seconds: float,
    perception: str,
    model_path: Path,
    key_paths: list[Path],
    metrics_path: Path,
) -> AgentBench:
    """The agent in real-time mode on the simulator; frame → command latency and the run."""
    from sim.noise_perception import ErrorModel, NoisePerceiver

    if seconds <= 0:
        raise ValueError("--seconds must be positive")
    if perception == "model":
        from robot_agent.agent import model_perceiver
        from robot_agent.perception import Perception

        net = Perception.from_file(model_path, key_paths)

        def make(world: SimWorld, lock: threading.Lock) -> FramePerceiver:
            return model_perceiver(net)  # runs outside the lock: inference is the slow part

    else:
        errors = ErrorModel.from_metrics(metrics_path)

        def make(world: SimWorld, lock: threading.Lock) -> FramePerceiver:
            noise = NoisePerceiver(world, errors)

            def run(frame: Any) -> Any:
                with lock:  # reads the world's truth
                    return noise(frame)

            return run

    r = run_realtime(scenario, make, seconds, render_frames=perception == "model")
    a = r.agent
    return AgentBench(
        scenario.name,
        perception,
        seconds,
        list(a.command_latency_ms),
        list(a.control_ms),
        r.world.distance_m,
        len(r.world.interventions),
        str(a.safety.state),
        r.physics_overruns,
    )
