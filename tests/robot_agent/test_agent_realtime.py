"""The agent's real-time mode on stand-in hardware: one scheduling core with lock-step, so a
LiDAR that sees nothing is a live sensor, not a frozen one, on either clock."""

from __future__ import annotations

import math
import threading

import numpy as np

from robot_agent.agent import Agent, AgentConfig, Hardware
from robot_agent.hardware import ImuSample, LidarScan, MonotonicClock, OdometrySample

SCANS = 60  # well past the frozen-sensor bound (safety.CAMERA_FROZEN_FRAMES = 15)


class _Still:
    """IMU, encoders and a drive for a robot standing still."""

    def __init__(self, clock: MonotonicClock) -> None:
        self.clock = clock
        self.stops = 0

    def read_imu(self) -> ImuSample:
        return ImuSample(self.clock.now(), 0.0)

    def read_odometry(self) -> OdometrySample:
        return OdometrySample(self.clock.now(), 0.0, 0.0)

    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        raise AssertionError("a robot that sees no rows must not drive")

    def stop(self) -> None:
        self.stops += 1


class _EmptyLidar:
    """A scanner with nothing in its plane: every beam inf, every scan freshly stamped.
    Sets ``done`` after ``SCANS`` scans, so the test counts scans, not seconds."""

    def __init__(self, clock: MonotonicClock) -> None:
        self.clock, self.count, self.done = clock, 0, threading.Event()

    def read(self) -> LidarScan | None:
        if self.count >= SCANS:
            self.done.set()
            return None
        self.count += 1
        return LidarScan(
            self.clock.now(), -math.pi / 2, math.radians(1.0), 10.0, np.full(181, np.inf)
        )


class _Port:
    def __init__(self, fn) -> None:  # type: ignore[no-untyped-def]
        self.read = fn


def test_an_empty_scan_is_not_reported_frozen_in_real_time() -> None:
    clock = MonotonicClock()
    still, lidar = _Still(clock), _EmptyLidar(clock)
    hw = Hardware(
        camera=_Port(lambda: None),
        imu=_Port(still.read_imu),
        odometry=_Port(still.read_odometry),
        drive=still,
        clock=clock,
        lidar=lidar,
    )
    agent = Agent(hw, None, AgentConfig(system="lidar"))
    agent.run_realtime(30.0, lidar.done)
    assert lidar.count == SCANS
    reasons = [r for ev in agent.safety.events for r in ev.reasons]
    assert not any("frozen" in r for r in reasons), reasons
    assert agent.safety._same_frames == 0  # every scan's digest differed from the last
    assert still.stops > 0
