"""Where the lane was: the lane's centre line over the last metres, in a dead-reckoned frame,
to start coasting through a gap from.

When a row goes missing for metres the estimator coasts on the encoders and the gyro, so the
robot keeps whatever heading error the estimate had as the gap began: 1° is 9 cm after 5 m.
The network's φ is the weak part there. Away from a gap it wanders by a few degrees over
metres on early-season frames, and as a gap comes into view it bends, seconds before the
visibility check misses the row (docs/perception.md, "Knowing when a row is not seen"). Its
lateral estimate, fused and held by the EKF, is steadier. So the
agent integrates its own path from the same encoder speed and gyro rate the EKF predicts
with, marks after each fused result where the lane centre was (the robot's position less its
estimated offset, across the estimated row direction), and when a row is lost fits a line
through the centre marks of a stretch that ends ``EXCLUDE_M`` before the loss: the row's
direction is the line's, so the heading to start coasting with is the path's yaw now less it.
The line also gives the robot's distance from it, but carried metres on with the line's
heading that is the rougher offset: the agent starts from the estimate's own offset at the
loss (the last results' d) and the line's heading.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from robot_agent.estimator import EstimatorState

# The stretch the line is fitted to (measured in docs/perception.md, "Knowing when a row is
# not seen"): it ends EXCLUDE_M before the loss, where the network's φ has not yet bent
# towards the gap (3 m: the agent's 5 s rewind at 0.6 m/s), and spans FIT_M. A longer one
# averages more marks but bends with the gyro's bias over its time (0.0005 rad/s/√s of
# random walk: about 0.004 rad/s a minute into a run, 1.3° over 6 s).
FIT_M = 4.0  # [m]
EXCLUDE_M = 3.0  # [m]
MIN_MARKS = 20  # a second of results at 20 FPS
MIN_SPAN_M = 2.0  # [m] the marks must cover at least this much of the stretch
# The gyro's bias turns the dead-reckoned frame: a straight row's direction in it (the path's
# yaw less the estimated φ, at each mark) turns at the bias. Its slope over the last
# DRIFT_WINDOW_S before the excluded stretch is the rate the coasting estimate corrects the
# gyro by (on a curved row the slope also holds the row's bend, which coasting needs too).
DRIFT_WINDOW_S = 30.0  # [s] the bias walks by 0.0027 rad/s in 30 s; φ's wander averages out
MIN_DRIFT_SPAN_S = 10.0  # [s] a shorter history gives no correction


@dataclass(frozen=True)
class LaneLine:
    heading_rad: float  # the robot's heading relative to the fitted line now
    left_offset_m: float  # how far left of the fitted centre line the robot is now
    marks: int
    residual_m: float  # RMS distance of the marks from the line


@dataclass
class RowMemory:
    fit_m: float = FIT_M
    exclude_m: float = EXCLUDE_M
    _x_m: float = field(init=False, default=0.0)
    _y_m: float = field(init=False, default=0.0)
    _yaw_rad: float = field(init=False, default=0.0)
    _path_m: float = field(init=False, default=0.0)
    _time_s: float = field(init=False, default=0.0)
    # (path length, time, centre x, centre y) after each fused result
    _marks: deque[tuple[float, float, float, float]] = field(init=False, default_factory=deque)
    # (path length, time, the row's direction in the path's frame) after each fused result
    _directions: deque[tuple[float, float, float]] = field(init=False, default_factory=deque)

    def move(self, speed_mps: float, yaw_rate_radps: float, dt_s: float) -> None:
        """One prediction step's inputs (the EKF's own): integrate the path."""
        if not dt_s > 0.0:
            return
        mid = self._yaw_rad + 0.5 * yaw_rate_radps * dt_s
        self._x_m += speed_mps * math.cos(mid) * dt_s
        self._y_m += speed_mps * math.sin(mid) * dt_s
        self._yaw_rad += yaw_rate_radps * dt_s
        self._path_m += abs(speed_mps) * dt_s
        self._time_s += dt_s

    def mark(self, state: EstimatorState) -> None:
        """A result was fused: remember where the lane centre is, by ``state``."""
        row_dir = self._yaw_rad - state.heading_rad
        off = state.left_offset_m
        cx = self._x_m + off * math.sin(row_dir)  # p − off · (−sin ψ, cos ψ)
        cy = self._y_m - off * math.cos(row_dir)
        self._marks.append((self._path_m, self._time_s, cx, cy))
        self._directions.append((self._path_m, self._time_s, row_dir))
        keep_from = self._path_m - self.fit_m - self.exclude_m
        while self._marks and self._marks[0][0] < keep_from:
            self._marks.popleft()
        while self._directions and self._directions[0][1] < self._time_s - 2 * DRIFT_WINDOW_S:
            self._directions.popleft()

    def forget(self) -> None:
        """The robot was moved (an operator's reset): the old marks are elsewhere now."""
        self._marks.clear()
        self._directions.clear()

    def drift_radps(self) -> float:
        """How fast the row's direction turned in the dead-reckoned frame over the
        ``DRIFT_WINDOW_S`` before the excluded stretch (the gyro's bias, and a curved row's
        bend); 0 with less than ``MIN_DRIFT_SPAN_S`` of marks."""
        end = self._path_m - self.exclude_m
        last = [(t, d) for s, t, d in self._directions if s <= end]
        if not last:
            return 0.0
        t_end = last[-1][0]
        pts = np.array([(t, d) for t, d in last if t >= t_end - DRIFT_WINDOW_S])
        if len(pts) < MIN_MARKS or pts[-1, 0] - pts[0, 0] < MIN_DRIFT_SPAN_S:
            return 0.0
        t = pts[:, 0] - pts[:, 0].mean()
        d = np.unwrap(pts[:, 1])
        return float(t @ (d - d.mean()) / (t @ t))

    def lane_line(self, drift_radps: float = 0.0) -> LaneLine | None:
        """The lane centre fitted to the marks of the stretch ``fit_m`` long that ends
        ``exclude_m`` back, and the robot's pose against it now, the line turned by
        ``drift_radps`` (``drift_radps()``) since the stretch; None with too few marks."""
        end = self._path_m - self.exclude_m
        kept = [(t, x, y) for s, t, x, y in self._marks if end - self.fit_m <= s <= end]
        if len(kept) < MIN_MARKS:
            return None
        pts = np.array([(x, y) for _, x, y in kept])
        since_s = self._time_s - float(np.mean([t for t, _, _ in kept]))
        centre = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        direction = vt[0]
        if direction @ np.array([math.cos(self._yaw_rad), math.sin(self._yaw_rad)]) < 0:
            direction = -direction
        along = (pts - centre) @ direction
        if float(along.max() - along.min()) < MIN_SPAN_M:
            return None
        normal = np.array([-direction[1], direction[0]])
        residual = float(np.sqrt(np.mean(((pts - centre) @ normal) ** 2)))
        row_dir = math.atan2(direction[1], direction[0]) + drift_radps * since_s
        heading = math.atan2(math.sin(self._yaw_rad - row_dir), math.cos(self._yaw_rad - row_dir))
        offset = float((np.array([self._x_m, self._y_m]) - centre) @ normal)
        return LaneLine(heading, offset, len(pts), residual)
