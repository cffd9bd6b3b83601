"""The pacer holds a simulation to the wall clock without racing to catch up."""

from __future__ import annotations

import pytest

from sim.pacing import MAX_LAG_S, MIN_SLEEP_S, Pacer


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += s


def test_real_time_waits_out_each_step_and_a_speed_up_waits_less() -> None:
    clock = FakeClock()
    pacer = Pacer(1.0, clock=clock, sleep=clock.sleep)
    for k in range(11):  # 10 ms steps that cost nothing to compute
        pacer.step(0.01 * k)
    assert clock.now == pytest.approx(100.1) and len(clock.slept) == 10
    fast = FakeClock()
    pacer = Pacer(10.0, clock=fast, sleep=fast.sleep)
    for k in range(101):
        pacer.step(0.01 * k)
    assert fast.now == pytest.approx(100.1, abs=MIN_SLEEP_S)  # 1 s simulated in 0.1 s


def test_after_a_pause_it_does_not_race_and_a_slow_cpu_is_not_slowed() -> None:
    clock = FakeClock()
    pacer = Pacer(1.0, clock=clock, sleep=clock.sleep)
    pacer.step(0.0)
    pacer.step(1.0)  # waits 1 s
    clock.now += 30.0  # paused: the world stood still for 30 s of wall clock
    pacer.step(1.01)
    pacer.step(1.02)  # counts afresh from the pause's end: 10 ms, not 30 s of catching up
    assert clock.slept[-1] == pytest.approx(0.01)
    before = len(clock.slept)
    clock.now += 0.2  # a step slower than real time, less than MAX_LAG_S: no sleep
    pacer.step(1.03)
    assert len(clock.slept) == before and MAX_LAG_S > 0.2


def test_the_pace_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive number of simulated seconds"):
        Pacer(0.0)
