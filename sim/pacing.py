"""Holding a simulation to the wall clock, for a simulated robot that people watch.

A simulated robot on a fleet drives its rows lock-step, as fast as the CPU allows: with the
error model a 30 m row takes about a second, where a robot takes 40 s at 0.8 m/s, so a
tablet sees a run start and end at once. ``Pacer`` sleeps each step until the wall clock has
caught up with the simulated time scaled by ``scale`` (1: real time). It never races to
catch up: after a pause (a paused run holds the world still while the wall clock goes on),
a help request or a slow step it starts counting afresh from where it is.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

# Further behind than this, the pacer gives up the lost time instead of running fast.
MAX_LAG_S = 0.5  # [s] wall clock: a pause or a slow frame, not jitter
MIN_SLEEP_S = 0.002  # [s] shorter waits are left to the next step (a sleep's own cost)


@dataclass
class Pacer:
    scale: float  # simulated seconds per wall second (1.0: real time)
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    _anchor: tuple[float, float] | None = field(init=False, default=None)  # (sim s, wall s)

    def __post_init__(self) -> None:
        if not self.scale > 0.0:
            raise ValueError(
                f"the pace must be a positive number of simulated seconds per wall second "
                f"(1 for real time), got {self.scale}"
            )

    def step(self, sim_s: float) -> None:
        """The simulation has reached ``sim_s``: wait until the wall clock has too."""
        now = self.clock()
        if self._anchor is None:
            self._anchor = (sim_s, now)
            return
        sim0, wall0 = self._anchor
        due = wall0 + (sim_s - sim0) / self.scale
        if due - now >= MIN_SLEEP_S:
            self.sleep(due - now)
        elif now - due > MAX_LAG_S or sim_s < sim0:
            self._anchor = (sim_s, now)  # behind (a pause) or a new row's clock: start afresh
