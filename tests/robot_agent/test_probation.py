"""The probation watch: a model that degrades after activation is caught with the reason; a
clean run passes only after both the metres and the minutes.

``Drive`` is the test double: a robot on the new model at 0.6 m/s and 15 FPS whose
perception is healthy until ``degrade_after_s`` and then goes bad the way the caller says.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pytest

from robot_agent.estimator import ACCEPTED, GATED, RESET
from robot_agent.probation import (
    MIN_DISTANCE_M,
    MIN_DURATION_S,
    WINDOW_FRAMES,
    ProbationConfig,
    ProbationWatch,
)
from robot_agent.records import PerceptionResult

FPS = 15.0
SPEED_MPS = 0.6

Degrade = Callable[[int], tuple[PerceptionResult, str | None]]


@dataclass
class Drive:
    watch: ProbationWatch
    t_s: float = 0.0
    odometer_m: float = 0.0
    frame: int = 0

    def healthy(self, k: int) -> tuple[PerceptionResult, str | None]:
        return PerceptionResult(0.5, 0.5, 2.3, 0.038, self.t_s, "sim-0.3"), ACCEPTED

    def run(self, seconds: float, perceive: Degrade | None = None, speed_mps: float = SPEED_MPS):
        for _ in range(round(seconds * FPS)):
            self.t_s += 1.0 / FPS
            self.odometer_m += speed_mps / FPS
            result, outcome = (perceive or self.healthy)(self.frame)
            self.watch.observe_frame(result, outcome)
            self.watch.observe_distance(self.odometer_m, self.t_s)
            self.frame += 1
            if self.watch.verdict().done:
                return


def test_clean_run_passes_after_the_metres_and_the_minutes() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)
    # 50 m at 0.6 m/s is 83 s: the metres come first, the verdict waits for the minutes
    d.run(MIN_DISTANCE_M / SPEED_MPS + 5.0)
    assert w.distance_m >= MIN_DISTANCE_M
    assert w.verdict().state == "pending"
    assert "of 300 s" in w.verdict().reason
    d.run(MIN_DURATION_S)  # stops at the verdict
    v = w.verdict()
    assert v.state == "pass", v.reason
    assert d.t_s == pytest.approx(MIN_DURATION_S, abs=0.2)
    assert "probation of sim-0.3 passed" in v.reason and "0 interventions" in v.reason


def test_minutes_without_metres_is_still_pending() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)
    d.run(MIN_DURATION_S + 60.0, speed_mps=0.1)  # 36 m in six minutes: standing in a turn
    assert w.elapsed_s > MIN_DURATION_S and w.distance_m < MIN_DISTANCE_M
    v = w.verdict()
    assert v.state == "pending" and v.reason.startswith("probation: 36.")


def test_rejections_rising_after_activation_fail_with_the_rate() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)
    d.run(60.0)
    assert w.verdict().state == "pending"

    def drifting(k: int) -> tuple[PerceptionResult, str | None]:  # every fourth gated
        r, _ = d.healthy(k)
        return r, GATED if k % 4 == 0 else ACCEPTED

    d.run(60.0, drifting)
    v = w.verdict()
    assert v.state == "fail"
    assert "of the last 150 frames" in v.reason
    assert "rejected by the EKF's innovation gate, at most 10%" in v.reason
    assert "probation of sim-0.3 broken after" in v.reason
    # caught within about one window (10 s) of the degradation, not averaged over the run
    assert d.t_s < 60.0 + WINDOW_FRAMES / FPS + 1.0


def test_resets_after_rejections_count_as_rejections() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)

    def resetting(k: int) -> tuple[PerceptionResult, str | None]:
        r, _ = d.healthy(k)
        return r, RESET if k % 4 == 0 else ACCEPTED

    d.run(30.0, resetting)
    v = w.verdict()
    assert (
        v.state == "fail" and "38 of the last 150 frames (25%) of its results rejected" in v.reason
    )


def test_sigma_blowing_up_fails() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)
    d.run(30.0)

    def unsure(k: int) -> tuple[PerceptionResult, str | None]:
        return PerceptionResult(0.5, 0.5, 15.0, 0.2, d.t_s, "sim-0.3"), ACCEPTED

    d.run(30.0, unsure)
    v = w.verdict()
    assert v.state == "fail" and "with σ beyond 8° / 0.12, at most 20%" in v.reason


def test_invalid_outputs_fail_as_perception_health() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)

    def broken(k: int) -> tuple[PerceptionResult, str | None]:
        h = float("nan") if k % 10 == 0 else 0.5
        return PerceptionResult(h, 0.5, 2.3, 0.038, d.t_s, "sim-0.3"), None

    d.run(30.0, broken)
    v = w.verdict()
    assert v.state == "fail" and "unusable (not finite or out of range), at most 5%" in v.reason


def test_a_few_rejections_are_not_a_breach() -> None:
    w = ProbationWatch(ProbationConfig(min_distance_m=10.0, min_duration_s=30.0), start_s=0.0)
    d = Drive(w)

    def sometimes(k: int) -> tuple[PerceptionResult, str | None]:  # 5%: under 10%
        r, _ = d.healthy(k)
        return r, GATED if k % 20 == 0 else ACCEPTED

    d.run(40.0, sometimes)
    assert w.verdict().state == "pass", w.verdict().reason


def test_a_perception_safety_stop_fails_but_an_operator_estop_does_not() -> None:
    w = ProbationWatch(start_s=0.0)
    d = Drive(w)
    d.run(20.0)
    w.observe_safety_stop(d.t_s, "estop", ["e-stop pressed"])
    w.observe_safety_stop(d.t_s, "stop", ["camera disconnected: no frame for 0.60 s"])
    assert w.verdict().state == "pending"
    assert w.ignored_stops == [
        "estop: e-stop pressed",
        "stop: camera disconnected: no frame for 0.60 s",
    ]
    w.observe_safety_stop(d.t_s + 0.1, "stop", ["perception stale: no usable result for 1.10 s"])
    v = w.verdict()
    assert v.state == "fail"
    assert "safety stopped the robot (stop: perception stale" in v.reason
    # latched: a later clean drive does not undo it
    d.run(MIN_DURATION_S)
    assert w.verdict() == v


def test_help_request_and_intervention_fail() -> None:
    w = ProbationWatch(start_s=0.0)
    w.observe_safety_stop(1.0, "help", ["perception unhealthy: 90% of results in 2 s ..."])
    assert w.verdict().state == "fail" and "(help: perception unhealthy" in w.verdict().reason
    w = ProbationWatch(start_s=0.0)
    Drive(w).run(10.0)
    w.observe_intervention(10.0, "lane_departure")
    v = w.verdict()
    assert v.state == "fail"
    assert "intervention (lane_departure) after 6.0 m" in v.reason and "at most 0" in v.reason
    lenient = ProbationWatch(ProbationConfig(max_interventions=1), start_s=0.0)
    lenient.observe_intervention(10.0, "stalk_contact")
    assert lenient.verdict().state == "pending"


def test_odometer_restarting_at_a_new_row_still_counts_and_bad_input_is_refused() -> None:
    w = ProbationWatch(start_s=0.0)
    for t, odo in ((1.0, 0.0), (2.0, 20.0), (3.0, 0.0), (4.0, 5.0)):
        w.observe_distance(odo, t)
    assert w.distance_m == pytest.approx(25.0) and w.elapsed_s == pytest.approx(4.0)
    with pytest.raises(ValueError, match="odometer_m must be a finite reading"):
        w.observe_distance(float("nan"), 5.0)
    with pytest.raises(ValueError, match="share in 0–1"):
        ProbationConfig(max_rejection_share=1.5)
    with pytest.raises(ValueError, match="window_frames must be at least 1"):
        ProbationConfig(window_frames=0)
