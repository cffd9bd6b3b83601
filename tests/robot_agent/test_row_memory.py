"""The row memory: the lane line of the metres before a gap and the gyro's drift, from a
dead-reckoned path and the estimator's states (robot_agent.row_memory)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.estimator import EstimatorState
from robot_agent.row_memory import RowMemory

W = 0.76
DT = 0.05


def _state(left_offset_m: float, heading_rad: float) -> EstimatorState:
    return EstimatorState(
        0.0, W / 2 - left_offset_m, W / 2 + left_offset_m, heading_rad, 0.0, np.eye(4), True
    )


def _drive(
    memory: RowMemory,
    seconds: float,
    bias_radps: float,
    heading_noise_rad: float = 0.0,
    seed: int = 0,
) -> tuple[float, float]:
    """Weave along a straight lane at 0.6 m/s; the gyro reads the true rate plus a bias and
    each estimate's φ has noise. Returns the true (left offset, heading) at the end."""
    rng = np.random.default_rng(seed)
    e, phi, v = 0.02, 0.0, 0.6
    for k in range(int(seconds / DT)):
        omega = 0.05 * math.sin(0.4 * k * DT)  # a gentle weave
        memory.move(v, omega + bias_radps, DT)
        e += v * math.sin(phi + 0.5 * omega * DT) * DT
        phi += omega * DT
        memory.mark(_state(e, phi + heading_noise_rad * rng.standard_normal()))
    return e, phi


def test_a_straight_lane_without_bias_gives_the_pose_against_it() -> None:
    memory = RowMemory()
    e, phi = _drive(memory, 20.0, bias_radps=0.0)
    line = memory.lane_line()
    assert line is not None and line.marks >= 20
    assert line.heading_rad == pytest.approx(phi, abs=math.radians(0.05))
    assert line.left_offset_m == pytest.approx(e, abs=0.005)
    assert memory.drift_radps() == pytest.approx(0.0, abs=1e-6)


def test_the_gyro_bias_is_measured_and_corrects_the_line() -> None:
    bias = 0.005  # rad/s: the simulator's bias walk 100 s into a run (1σ)
    memory = RowMemory()
    _, phi = _drive(memory, 40.0, bias_radps=bias, heading_noise_rad=math.radians(2.0))
    drift = memory.drift_radps()
    assert drift == pytest.approx(bias, abs=0.001)
    corrected = memory.lane_line(drift)
    uncorrected = memory.lane_line()
    assert corrected is not None and uncorrected is not None
    assert abs(corrected.heading_rad - phi) < math.radians(0.3)
    # without the correction the line is off by the bias over the seconds since the stretch
    assert abs(uncorrected.heading_rad - phi) > 3 * abs(corrected.heading_rad - phi)


def test_too_short_a_history_gives_nothing() -> None:
    memory = RowMemory()
    _drive(memory, 4.0, bias_radps=0.003)  # 2.4 m: all of it inside the excluded 3 m
    assert memory.lane_line() is None
    assert memory.drift_radps() == 0.0


def test_forget_drops_the_marks() -> None:
    memory = RowMemory()
    _drive(memory, 20.0, bias_radps=0.0)
    memory.forget()
    assert memory.lane_line() is None
    assert memory.drift_radps() == 0.0
