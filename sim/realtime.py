"""The simulator on a wall clock: physics in its own thread at real time, hardware ports
behind one lock, so the agent's real-time mode (threads, wall clock) can drive it as it would
drive a robot — and its frame-to-command latency can be measured.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_agent.agent import Agent, AgentConfig, FramePerceiver, Hardware
from sim.scenario import Scenario
from sim.world import SimWorld


class _Locked:
    """A hardware port whose every call holds the world's lock."""

    def __init__(self, port: Any, lock: threading.Lock) -> None:
        self._port, self._lock = port, lock

    def __getattr__(self, name: str) -> Any:
        fn = getattr(self._port, name)

        def call(*args: Any, **kwargs: Any) -> Any:
            with self._lock:
                return fn(*args, **kwargs)

        return call


@dataclass
class RealtimeResult:
    agent: Agent
    world: SimWorld
    physics_overruns: int  # physics steps that finished later than their wall time


def run_realtime(
    scenario: Scenario,
    make_perceiver: Callable[[SimWorld, threading.Lock], FramePerceiver],
    duration_s: float,
    *,
    render_frames: bool,
    config: AgentConfig | None = None,
) -> RealtimeResult:
    world = SimWorld(scenario, render_frames=render_frames, frame_events=not render_frames)
    lock = threading.Lock()
    stop = threading.Event()
    overruns = [0]

    def physics() -> None:
        t0 = time.monotonic()
        while not stop.is_set():
            with lock:
                world.step()
                due = t0 + world.t_s
            slack = due - time.monotonic()
            if slack > 0:
                time.sleep(slack)
            else:
                overruns[0] += 1

    ports = (world.camera, world.imu, world.odometry, world.drive, world.clock)
    hw = Hardware(*(_Locked(p, lock) for p in ports))
    agent = Agent(hw, make_perceiver(world, lock), config or AgentConfig())
    thread = threading.Thread(target=physics, name="physics", daemon=True)
    thread.start()
    try:
        agent.run_realtime(duration_s)
    finally:
        stop.set()
        thread.join(2.0)
    return RealtimeResult(agent, world, overruns[0])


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
    model_path: Any,
    key_paths: list[Any],
    metrics_path: Any,
) -> list[str]:
    """The agent in real-time mode on the simulator; frame → command latency and the run."""
    from sim.noise_perception import ErrorModel, NoisePerceiver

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
    control = np.asarray(a.control_ms) if a.control_ms else np.zeros(1)
    return [
        f"bench agent: {scenario.name}, {perception} perception, real-time mode for "
        f"{seconds:g} s (threads, wall clock; physics at 100 Hz in its own thread)",
        latency_summary(a.command_latency_ms) + " (target p99 ≤ 50 ms)",
        f"control step: p50 {np.median(control):.2f} ms, p99 {np.percentile(control, 99):.2f} ms "
        f"over {len(a.control_ms)} steps",
        f"drove {r.world.distance_m:.1f} m, {len(r.world.interventions)} interventions, safety "
        f"{a.safety.state}; physics steps late: {r.physics_overruns}",
    ]
