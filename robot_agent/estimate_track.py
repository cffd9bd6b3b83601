"""The estimate and what a rewind needs: the EKF, copies of it every ``SNAPSHOT_EVERY_S``
and the inputs since, the row memory (``robot_agent.row_memory``) and the drift a coast takes
off the gyro.

The agent drives it (``robot_agent.agent``: predict at the control rate, update per fused
result, rewind when a row is lost, reset after an operator's reset), and ``agent replay``
drives a fresh one with the same calls from a run log (``robot_agent.replay``), so that a
recorded run replays exactly, coasts included.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field

from robot_agent.estimator import (
    ControlInput,
    Estimator,
    EstimatorConfig,
    EstimatorState,
    Measurement,
    UpdateResult,
)
from robot_agent.row_memory import RowMemory

# How far back a lost row rewinds the estimate: the network's φ bends as a gap comes into
# view, before the band (0.5–2.5 m ahead) misses the row and the judging metre declares it
# lost; 5 s at 0.6 m/s reaches 3 m back, before both.
REWIND_S = 5.0
SNAPSHOT_EVERY_S = 0.5  # copies of the estimator kept for a rewind, one per this period
# A lost row restarts the estimate from the lane line of the metres before the gap
# (robot_agent.row_memory) with these σ: the line's heading is good to about half a degree
# over its 4 m, its offset to the EKF's few centimetres.
MEMORY_SIGMA_HEADING_DEG = 0.5
MEMORY_SIGMA_RATIO = 0.03


@dataclass
class EstimateTrack:
    config: EstimatorConfig
    stamp_s: float
    estimator: Estimator = field(init=False)
    row_memory: RowMemory = field(init=False, default_factory=RowMemory)
    coast_drift_radps: float = field(init=False, default=0.0)  # what coasting takes off the gyro
    _snapshots: deque[tuple[float, Estimator]] = field(init=False, default_factory=deque)
    _inputs: deque[tuple[float, ControlInput, float]] = field(init=False, default_factory=deque)

    def __post_init__(self) -> None:
        self.estimator = self._fresh(self.stamp_s)

    def _fresh(self, stamp_s: float) -> Estimator:
        return Estimator(self.config, stamp_s=stamp_s)

    @property
    def state(self) -> EstimatorState:
        return self.estimator.state

    def predict(self, now_s: float, u: ControlInput, dt_s: float, coasting: bool) -> EstimatorState:
        """One control step's prediction with the measured ``u``: while ``coasting`` (a row
        lost, nothing fused) the gyro less the drift the row memory measured before the gap."""
        if not coasting:
            self.coast_drift_radps = 0.0
        state = self.estimator.predict(self._coasting(u), dt_s)
        self.row_memory.move(u.speed_mps, u.yaw_rate_radps, dt_s)
        self._remember(now_s, u, dt_s)
        return state

    def update(self, m: Measurement, stamp_s: float) -> UpdateResult:
        """Fuse one result; a used one marks the row memory."""
        result = self.estimator.update(m, stamp_s)
        if result.used:
            self.row_memory.mark(self.estimator.state)
        return result

    def rewind(self) -> bool | None:
        """A row was just declared lost: go back to the estimate of ``REWIND_S`` ago (or the
        oldest kept) and replay the encoder and gyro inputs since, without the measurements;
        where the row memory has a lane line, restart from its heading and the offset at the
        loss. Returns whether it restarted from the line; None when there was nothing to
        rewind to."""
        if not self._snapshots:
            return None
        stamp, kept = self._snapshots[0]
        latest = self.estimator.state  # its offset: the last results' d, fused until the loss
        estimator = copy.deepcopy(kept)
        self.coast_drift_radps = self.row_memory.drift_radps()
        for t, u, dt in self._inputs:
            if t > stamp + 1e-9:
                estimator.predict(self._coasting(u), dt)
        self.estimator = estimator
        self._snapshots.clear()
        line = self.row_memory.lane_line(self.coast_drift_radps)
        if line is None or not latest.initialised:
            return False
        # the line's heading, not the rewound one (robot_agent.row_memory); the offset of the
        # estimate at the loss, not the line's: in gaps-5m the line's, carried 3 m on with its
        # heading, was 8-24 cm off where the last results' was within 1 cm
        w = self.config.lane_width_m
        self.estimator = self._fresh(estimator.stamp_s)
        self.estimator.update(
            Measurement(
                math.degrees(line.heading_rad),
                0.5 - latest.left_offset_m / w,
                MEMORY_SIGMA_HEADING_DEG,
                MEMORY_SIGMA_RATIO,
            )
        )
        return True

    def reset(self, now_s: float) -> None:
        """After an operator's reset: a fresh estimate, nothing to rewind to, no memory."""
        self.estimator = self._fresh(now_s)
        self._snapshots.clear()
        self._inputs.clear()
        self.row_memory.forget()
        self.coast_drift_radps = 0.0

    def _coasting(self, u: ControlInput) -> ControlInput:
        if self.coast_drift_radps == 0.0:
            return u
        return ControlInput(u.speed_mps, u.yaw_rate_radps - self.coast_drift_radps)

    def _remember(self, now_s: float, u: ControlInput, dt_s: float) -> None:
        """Keep the inputs and, every ``SNAPSHOT_EVERY_S``, a copy of the estimator, for the
        last ``REWIND_S`` and one period more."""
        self._inputs.append((now_s, u, dt_s))
        if not self._snapshots or now_s - self._snapshots[-1][0] >= SNAPSHOT_EVERY_S:
            self._snapshots.append((now_s, copy.deepcopy(self.estimator)))
        keep_s = now_s - REWIND_S - SNAPSHOT_EVERY_S
        while len(self._snapshots) > 1 and self._snapshots[1][0] <= now_s - REWIND_S:
            self._snapshots.popleft()
        while self._inputs and self._inputs[0][0] < keep_s:
            self._inputs.popleft()
