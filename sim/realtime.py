"""The simulator on a wall clock: physics in its own thread at real time, hardware ports
behind one lock, so the agent's real-time mode (threads, wall clock) can drive it as it would
drive a robot; `cropfollow bench agent` measures its frame-to-command latency on it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from robot_agent.agent import Agent, AgentConfig, FramePerceiver, Hardware
from robot_agent.run_log import RunLog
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
    log: RunLog | None = None,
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
    agent = Agent(hw, make_perceiver(world, lock), config or AgentConfig(), log)
    thread = threading.Thread(target=physics, name="physics", daemon=True)
    thread.start()
    try:
        agent.run_realtime(duration_s)
    finally:
        stop.set()
        thread.join(2.0)
    return RealtimeResult(agent, world, overruns[0])
