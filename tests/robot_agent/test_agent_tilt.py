"""The agent hands perception each frame with the body's roll and pitch from the IMU (the
keypoint family adds them to the camera's mount), only where it uses an IMU that has them."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.agent import Agent, AgentConfig, Hardware
from robot_agent.hardware import CameraFrame, ImuSample, OdometrySample
from robot_agent.records import Observation


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


class _Bench:
    """One camera frame a tick, an IMU with (or without) attitude, a drive that records."""

    def __init__(self, clock: _Clock, attitude: tuple[float, float] | None) -> None:
        self.clock, self.attitude, self.seq = clock, attitude, 0

    def read_frame(self) -> CameraFrame:
        self.seq += 1
        return CameraFrame(np.zeros((24, 32, 3), np.uint8) + self.seq % 7, self.clock.t, self.seq)

    def read_imu(self) -> ImuSample:
        roll, pitch = self.attitude or (None, None)
        return ImuSample(self.clock.t, 0.0, roll, pitch)

    def read_odometry(self) -> OdometrySample:
        return OdometrySample(self.clock.t, 0.0, 0.0)

    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        pass

    def stop(self) -> None:
        pass


class _Port:
    def __init__(self, fn) -> None:  # type: ignore[no-untyped-def]
        self.read = fn


def _tilts_seen(attitude: tuple[float, float] | None, use_imu: bool) -> list:
    clock = _Clock()
    bench = _Bench(clock, attitude)
    seen: list = []

    def perceive(frame: CameraFrame) -> Observation:
        seen.append(frame.tilt_deg)
        return Observation(0.0, 0.5, 1.0, 0.05, frame.stamp_s, "test")

    hw = Hardware(
        camera=_Port(bench.read_frame),
        imu=_Port(bench.read_imu),
        odometry=_Port(bench.read_odometry),
        drive=bench,
        clock=clock,
    )
    agent = Agent(hw, perceive, AgentConfig(use_imu=use_imu))
    for _ in range(5):
        clock.t += 0.1
        agent.tick()
    return seen


def test_frames_carry_the_imus_roll_and_pitch() -> None:
    seen = _tilts_seen((2.5, -1.5), use_imu=True)
    assert len(seen) >= 3 and all(t == pytest.approx((2.5, -1.5)) for t in seen)


def test_no_tilt_without_an_imu_attitude_or_when_the_imu_is_not_used() -> None:
    assert set(_tilts_seen(None, use_imu=True)) == {None}  # a gyro alone
    assert set(_tilts_seen((2.5, -1.5), use_imu=False)) == {None}
