"""Watchdogs and the e-stop latch: explicit states, each with the reasons that put it there.

States, most severe first:
- ESTOP: latched by an operator or a fault handler; only ``reset()`` clears it.
- HELP: perception has been unhealthy (σ or innovation too large, or its outputs invalid)
  for too long, or a row has not been seen for ``blind_help_after_m`` of driving; the robot
  stops and asks a person. Latched until ``reset()``: a model that has lost the row does not
  get to decide on its own that it has found it again.
- STOP: a sensor is missing (camera disconnected or frozen, IMU or encoders silent, perception
  stale for long); clears by itself once the sensor is back.
- SLOW: perception is late but not yet stale, or a row is not seen (the estimator coasts on
  odometry and the gyro meanwhile); drive at reduced speed.
- NOMINAL.

The agent feeds observations as they happen (``observe_*``) and asks ``check(now_s)`` once
per control step; ``check`` returns the decision and records every state change as an event.

A row is judged over the last ``blind_window_m`` driven (odometry's distance, so standing
still judges nothing): it is *lost* once at least ``blind_lost_share`` of the results there
did not see it (``robot_agent.row_visibility``; a result only unsure of it counts
``UNSURE_MISS``), and found again when the share falls below ``blind_found_share`` or, on a
coast that does not start from the lane line, every result over the last
``blind_found_run_m`` saw it. Single
frames that miss a row (a leaf, a short emergence gap) do not slow the robot; a row missing
for a metre does. The distance to help counts over the whole
stretch with a row lost (``coast_m``): where the left row's gap runs into the right's, the
estimate has coasted since the first, and its error has grown all that way.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from cropfollow.messages import SAFETY_STATES, SafetyState

NOMINAL: SafetyState = "nominal"
SLOW: SafetyState = "slow"
STOP: SafetyState = "stop"
HELP: SafetyState = "help"
ESTOP: SafetyState = "estop"
SEVERITY: dict[SafetyState, int] = {s: i for i, s in enumerate(SAFETY_STATES)}

PERCEPTION_SLOW_AFTER_S = 0.3  # six frames missed at 20 FPS
PERCEPTION_STOP_AFTER_S = 1.0  # at 0.6 m/s, 0.6 m driven blind
CAMERA_TIMEOUT_S = 0.5  # no frame at all: disconnected
CAMERA_FROZEN_FRAMES = 15  # identical frames in a row: a frozen driver repeats its buffer
IMU_TIMEOUT_S = 0.2  # the gyro runs at 100 Hz
ODOMETRY_TIMEOUT_S = 0.2  # encoders at 50–100 Hz
MAX_SIGMA_HEADING_DEG = 8.0  # the model says it does not know
MAX_SIGMA_RATIO = 0.12
MAX_HEADING_DEG = 60.0  # beyond the training range (±30°) by a wide margin
RATIO_RANGE = (-0.2, 1.2)  # d outside the lane by more than a fifth of it
UNHEALTHY_WINDOW_S = 2.0  # perception health is judged over this window
UNHEALTHY_SHARE = 0.8  # ... and is unhealthy when this share of its results are
SLOW_SPEED_SCALE = 0.5
MIN_HEALTH_RESULTS = 5  # judge health on at least this many results
# Rows not seen (docs/perception.md, "Knowing when a row is not seen").
BLIND_WINDOW_M = 1.0  # judge each row over the last metre driven: 25 results at 0.6 m/s, 15 FPS
# lost at this share of a metre's results missing it (per frame, 0.1% of rows there missed)
BLIND_LOST_SHARE = 0.5
# found again below this share: the hysteresis keeps a gap lost through the odd green frame
# (weeds, leaves of the next row)
BLIND_FOUND_SHARE = 0.25
BLIND_MIN_RESULTS = 5  # judge a row on at least this many results in the window
# ... or, on a coast that asks after BLIND_HELP_AFTER_M, found again once every result over
# this much driven saw it (at least BLIND_MIN_RESULTS of them): by the share alone a lost row
# is found only after 0.75 m of results see it, and the estimate coasts on all that way with
# the row in plain view, which a 2 m coast cannot spare (late-gaps seed 0 stopped with both
# rows in view). A run of results is more than the odd green frame the share's hysteresis is
# there for. A coast from the lane line keeps the share alone: its 5.5 m cover two gaps close
# together as one stretch from the line, where a row found between them would start the
# second without it, to ask after 2 m (gaps-5m seed 16; docs/perception.md, "Finding a row
# again"). Design choice.
BLIND_FOUND_RUN_M = 0.3
# A result the agent is only unsure of (under a closed canopy: σ of d over the fixed floor but
# under the row's own level's bar, robot_agent.row_visibility.CanopySigmaReference) counts as
# this much of a miss. Not counted at all, a stretch of such results would go unjudged while
# the estimate coasts; as a full miss, a weedy field's scatter over the floor stops the robot.
# Over half, so a metre of unsure results is lost even with a sixth of them seen (0.6 × 5/6 =
# 0.5); three unsure in five (weedy soybean) are 0.36 of a miss. Design choice; measured
# against not counting them in docs/perception.md.
UNSURE_MISS = 0.6
# Coasting on odometry and the gyro keeps the estimate's heading error at the gap: in
# early-long-gaps seed 4 help after 3 m without the agent's rewind let the robot leave its
# lane first, help after 2 m with it stops the robot inside (docs/perception.md). The
# distance counts from the first miss in the judging window, up to BLIND_WINDOW_M before the
# loss, so 2 m here is 1-2 m driven after it. Coasting 5.5 m from every loss crosses most
# 5 m gaps but leaves the lane in some longer ones (the gap-crossing measurement in
# docs/perception.md, "Crossing 5 m gaps"), so 2 m stays for a coast that does not begin
# from the row memory's lane line (BLIND_HELP_AFTER_LINE_M below).
BLIND_HELP_AFTER_M = 2.0
# The speed while a row is lost, a share of the cruise speed. Coasting drifts with the gyro's
# bias over time, so the lateral error after a gap grows with the square of the time spent
# in it (1/2 b v t^2: 5 m at 0.3 m/s with b = 0.005 rad/s is 21 cm, at 0.48 m/s 13 cm): a
# longer coast wants a higher share (the measurement above used 0.8).
BLIND_SPEED_SCALE = SLOW_SPEED_SCALE
# A coast that begins from the row memory's lane line (robot_agent.row_memory: the lane centre
# fitted to the results of the metres before the gap) carries little heading error into it:
# in the gap-crossing measurement (docs/perception.md, "Crossing 5 m gaps") every 5 m gap
# coasted from the line for 5.5 m at 0.8 of the cruise speed was crossed in the lane, where
# coasts without it touched stalks in 4 of 10. Such a coast may go on for this far, at this
# speed, when the canopy is open (the agent says so: under a closed canopy a gap is found
# late, from σ); one without the line (a gap soon after the start, after a restart or an
# earlier gap) asks for help after BLIND_HELP_AFTER_M.
BLIND_HELP_AFTER_LINE_M = 5.5  # [m] the longest gap drawn in gaps-5m
BLIND_LINE_SPEED_SCALE = 0.8
# Following one row while the other is missing (the agent fuses results from the row that is
# there with the canopy open): slower, as after a loss, and a person is asked after this much
# of a row missing (a gap longer than emergence gaps are: a row end, a washout, a blocked
# view), whatever the other row says.
ONE_ROW_HELP_AFTER_M = 20.0  # [m] the longest gap drawn in the long-gap fields is 16 m
ONE_ROW_SPEED_SCALE = BLIND_LINE_SPEED_SCALE
ROWS = ("left", "right")


@dataclass(frozen=True)
class SafetyConfig:
    perception_slow_after_s: float = PERCEPTION_SLOW_AFTER_S
    perception_stop_after_s: float = PERCEPTION_STOP_AFTER_S
    camera_timeout_s: float = CAMERA_TIMEOUT_S
    camera_frozen_frames: int = CAMERA_FROZEN_FRAMES
    imu_timeout_s: float = IMU_TIMEOUT_S
    odometry_timeout_s: float = ODOMETRY_TIMEOUT_S
    max_sigma_heading_deg: float = MAX_SIGMA_HEADING_DEG
    max_sigma_ratio: float = MAX_SIGMA_RATIO
    unhealthy_window_s: float = UNHEALTHY_WINDOW_S
    unhealthy_share: float = UNHEALTHY_SHARE
    slow_speed_scale: float = SLOW_SPEED_SCALE
    blind_window_m: float = BLIND_WINDOW_M
    blind_lost_share: float = BLIND_LOST_SHARE
    blind_found_share: float = BLIND_FOUND_SHARE
    blind_found_run_m: float = BLIND_FOUND_RUN_M  # 0: by the share alone
    blind_help_after_m: float = BLIND_HELP_AFTER_M
    blind_speed_scale: float = BLIND_SPEED_SCALE
    blind_help_after_line_m: float = BLIND_HELP_AFTER_LINE_M
    blind_line_speed_scale: float = BLIND_LINE_SPEED_SCALE
    one_row_help_after_m: float = ONE_ROW_HELP_AFTER_M
    one_row_speed_scale: float = ONE_ROW_SPEED_SCALE
    use_imu: bool = True
    sensor_name: str = "camera"  # the primary sensor (the LiDAR baseline watches its scanner)


@dataclass(frozen=True)
class SafetyDecision:
    state: SafetyState
    reasons: tuple[str, ...]
    speed_scale: float  # multiply the cruise speed by this (0 when stopped)

    @property
    def may_drive(self) -> bool:
        return self.speed_scale > 0.0


@dataclass(frozen=True)
class SafetyEvent:
    stamp_s: float
    previous: SafetyState
    state: SafetyState
    reasons: tuple[str, ...]


def _rows_named(rows: Iterable[str]) -> str:
    """The rows a safety reason names: 'left row', 'left and right rows'."""
    named = list(rows)
    return " and ".join(named) + (" rows" if len(named) > 1 else " row")


def output_problem(
    heading_deg: float, ratio: float, sigma_heading_deg: float | None, sigma_ratio: float | None
) -> str | None:
    """Why a perception output cannot be used at all, or None."""
    values = [heading_deg, ratio] + [v for v in (sigma_heading_deg, sigma_ratio) if v is not None]
    if not all(math.isfinite(v) for v in values):
        return "perception output is NaN or infinite"
    if abs(heading_deg) > MAX_HEADING_DEG:
        return f"perception heading {heading_deg:.0f}° is beyond ±{MAX_HEADING_DEG:.0f}°"
    if not RATIO_RANGE[0] <= ratio <= RATIO_RANGE[1]:
        return f"perception ratio {ratio:.2f} is outside {RATIO_RANGE}"
    return None


@dataclass
class Safety:
    config: SafetyConfig = field(default_factory=SafetyConfig)
    start_s: float = 0.0
    events: list[SafetyEvent] = field(default_factory=list)
    _state: SafetyState = field(init=False, default=NOMINAL)
    _latched: tuple[str, tuple[str, ...]] | None = field(init=False, default=None)
    _last_frame_s: float | None = field(init=False, default=None)
    _last_digest: bytes | None = field(init=False, default=None)
    _same_frames: int = field(init=False, default=0)
    _last_good_perception_s: float | None = field(init=False, default=None)
    _health: deque[tuple[float, bool]] = field(init=False, default_factory=deque)
    _last_imu_s: float | None = field(init=False, default=None)
    _last_odometry_s: float | None = field(init=False, default=None)
    _last_speed_mps: float = field(init=False, default=0.0)
    _odometer_m: float = field(init=False, default=0.0)  # distance driven, from the encoders
    # per row: (odometer, how much the result missed it: 1, UNSURE_MISS or 0) of the results
    # in the window, and where it was lost
    _row_history: dict[str, deque[tuple[float, float]]] = field(
        init=False, default_factory=lambda: {r: deque() for r in ROWS}
    )
    _lost_since_m: dict[str, float | None] = field(
        init=False, default_factory=lambda: dict.fromkeys(ROWS)
    )
    # where the present stretch with a row lost began: one row's gap running into the other's
    # is one coast, since nothing is fused until both rows are back
    _coast_since_m: float | None = field(init=False, default=None)
    _coast_rows: set[str] = field(init=False, default_factory=set)  # rows lost in it
    _coast_line: bool = field(init=False, default=False)  # did it begin from the lane line
    # a row is lost but the last result was fused (from the other row): following, not coasting
    _following: bool = field(init=False, default=False)

    # ---- observations -----------------------------------------------------------------
    def observe_frame(self, stamp_s: float, digest: bytes) -> None:
        """A camera frame arrived; ``digest`` is a hash of (a sample of) its pixels."""
        self._same_frames = self._same_frames + 1 if digest == self._last_digest else 0
        self._last_digest, self._last_frame_s = digest, stamp_s

    def observe_perception(
        self,
        stamp_s: float,
        heading_deg: float,
        ratio: float,
        sigma_heading_deg: float | None = None,
        sigma_ratio: float | None = None,
        gated: bool = False,
        rows_unseen: tuple[str, ...] | None = None,
        rows_unsure: tuple[str, ...] = (),
        measured: bool = False,
    ) -> str | None:
        """A perception result (``gated``: the estimator rejected it; ``rows_unseen``: the
        rows, "left" and/or "right", it did not see, None when visibility is not measured;
        ``rows_unsure``: rows among them it is only unsure of, which count ``UNSURE_MISS``
        of a miss; ``measured``: the agent fused it, so while a row is lost the robot follows
        the other one rather than coasting). Returns why the output is unusable, or None when
        it may be fused."""
        problem = output_problem(heading_deg, ratio, sigma_heading_deg, sigma_ratio)
        confident = (
            sigma_heading_deg is None or sigma_heading_deg <= self.config.max_sigma_heading_deg
        ) and (sigma_ratio is None or sigma_ratio <= self.config.max_sigma_ratio)
        healthy = problem is None and confident and not gated
        self._health.append((stamp_s, healthy))
        if problem is None:
            self._last_good_perception_s = stamp_s
            if rows_unseen is not None:
                self._observe_rows(rows_unseen, rows_unsure)
        if self._coast_since_m is not None and measured:
            # following the row that is there: the coast, if one comes, starts from here
            self._coast_since_m = self._odometer_m
            self._coast_line = False
        self._following = measured and self._coast_since_m is not None
        return problem

    def _observe_rows(self, rows_unseen: tuple[str, ...], rows_unsure: tuple[str, ...]) -> None:
        unknown = (set(rows_unseen) | set(rows_unsure)) - set(ROWS)
        if unknown:
            raise ValueError(f"rows_unseen names rows {sorted(unknown)}; rows are {ROWS}")
        if not set(rows_unsure) <= set(rows_unseen):
            raise ValueError(
                f"rows_unsure {rows_unsure} must be among rows_unseen {rows_unseen}: a row "
                "perception is unsure of is one it did not see at the fixed threshold"
            )
        cfg, odo = self.config, self._odometer_m
        for row in ROWS:
            history = self._row_history[row]
            miss = UNSURE_MISS if row in rows_unsure else float(row in rows_unseen)
            history.append((odo, miss))
            while history and history[0][0] < odo - cfg.blind_window_m:
                history.popleft()
            if len(history) < BLIND_MIN_RESULTS:
                continue
            share = sum(m for _, m in history) / len(history)
            if self._lost_since_m[row] is None and share >= cfg.blind_lost_share:
                self._lost_since_m[row] = next(m for m, miss in history if miss > 0)
            elif self._lost_since_m[row] is not None and share < cfg.blind_found_share:
                self._lost_since_m[row] = None
            elif (
                self._lost_since_m[row] is not None
                and not self._coast_line
                and self._seen_throughout(history, odo)
            ):
                self._lost_since_m[row] = None
                # found by the run: the misses before it are the gap's, and judged again
                # they would lose the row on the next result
                while history and history[0][0] < odo - cfg.blind_found_run_m:
                    history.popleft()
        lost = [m for m in self._lost_since_m.values() if m is not None]
        if not lost:
            self._coast_since_m = None
            self._coast_rows.clear()
            self._coast_line = False
            return
        if self._coast_since_m is None:
            self._coast_since_m = min(lost)
        self._coast_rows.update(r for r, m in self._lost_since_m.items() if m is not None)

    def _seen_throughout(self, history: deque[tuple[float, float]], odo_m: float) -> bool:
        """Whether every result over the last ``blind_found_run_m`` driven saw the row, with
        at least BLIND_MIN_RESULTS of them and the run reaching back that far."""
        run_m = self.config.blind_found_run_m
        if run_m <= 0:
            return False
        for count, (at_m, miss) in enumerate(reversed(history)):
            if odo_m - at_m > run_m:
                return count >= BLIND_MIN_RESULTS
            if miss > 0:
                return False
        return False  # the window holds no result from that far back: not yet a run

    def observe_imu(self, stamp_s: float) -> None:
        self._last_imu_s = stamp_s

    def observe_odometry(self, stamp_s: float, speed_mps: float | None = None) -> None:
        """An encoder sample; with its speed, safety keeps the distance driven (how far a
        row has gone unseen)."""
        if self._last_odometry_s is not None and stamp_s > self._last_odometry_s:
            self._odometer_m += abs(self._last_speed_mps) * (stamp_s - self._last_odometry_s)
        if speed_mps is not None and math.isfinite(speed_mps):
            self._last_speed_mps = speed_mps
        self._last_odometry_s = stamp_s

    @property
    def odometer_m(self) -> float:
        """Distance driven since start, from the encoders' speeds."""
        return self._odometer_m

    def blind_m(self) -> dict[str, float]:
        """Per lost row, how far the robot has driven since it was lost."""
        return {
            row: self._odometer_m - since
            for row, since in self._lost_since_m.items()
            if since is not None
        }

    def coast_from_line(self, from_line: bool) -> None:
        """Whether the present stretch's coast began from the row memory's lane line (the
        agent says so as it rewinds at the stretch's first loss): it may then coast for
        ``blind_help_after_line_m`` at ``blind_line_speed_scale``."""
        if self._coast_since_m is not None:
            self._coast_line = from_line

    def coast_m(self) -> float:
        """How far the robot has driven since a row was first lost in the present stretch
        with one or both rows lost (overlapping gaps, one row then the other, count as one);
        0 with both rows seen."""
        if self._coast_since_m is None:
            return 0.0
        return self._odometer_m - self._coast_since_m

    # ---- operator ---------------------------------------------------------------------
    def estop(self, now_s: float, reason: str = "e-stop pressed") -> SafetyDecision:
        self._latched = (ESTOP, (reason,))
        return self.check(now_s)

    def reset(self, now_s: float) -> SafetyDecision:
        """Clear a latched e-stop or help request (an explicit operator action)."""
        self._latched = None
        self._health.clear()
        for row in ROWS:  # the person has seen where the robot is: judge the rows afresh
            self._row_history[row].clear()
            self._lost_since_m[row] = None
        self._coast_since_m = None
        self._coast_rows.clear()
        self._coast_line = False
        self._following = False
        return self.check(now_s)

    # ---- decision ---------------------------------------------------------------------
    def _since(self, stamp: float | None, now_s: float) -> float:
        return now_s - (self.start_s if stamp is None else stamp)

    def check(self, now_s: float) -> SafetyDecision:
        cfg = self.config
        found: list[tuple[str, str]] = []
        blind_slow = ""  # the reason for slowing while a row is not seen, if that is one
        if self._since(self._last_frame_s, now_s) > cfg.camera_timeout_s:
            found.append(
                (
                    STOP,
                    f"{cfg.sensor_name} disconnected: no frame for "
                    f"{self._since(self._last_frame_s, now_s):.2f} s",
                )
            )
        elif self._same_frames >= cfg.camera_frozen_frames:
            found.append(
                (STOP, f"{cfg.sensor_name} frozen: {self._same_frames + 1} identical frames")
            )
        stale = self._since(self._last_good_perception_s, now_s)
        if stale > cfg.perception_stop_after_s:
            found.append((STOP, f"perception stale: no usable result for {stale:.2f} s"))
        elif stale > cfg.perception_slow_after_s:
            found.append((SLOW, f"perception late: {stale:.2f} s since the last result"))
        if cfg.use_imu and self._since(self._last_imu_s, now_s) > cfg.imu_timeout_s:
            found.append((STOP, f"IMU silent for {self._since(self._last_imu_s, now_s):.2f} s"))
        if self._since(self._last_odometry_s, now_s) > cfg.odometry_timeout_s:
            found.append(
                (STOP, f"encoders silent for {self._since(self._last_odometry_s, now_s):.2f} s")
            )
        while self._health and self._health[0][0] < now_s - cfg.unhealthy_window_s:
            self._health.popleft()
        if (
            len(self._health) >= MIN_HEALTH_RESULTS
            and self._since(None, now_s) >= cfg.unhealthy_window_s
        ):
            bad = sum(1 for _, ok in self._health if not ok) / len(self._health)
            if bad >= cfg.unhealthy_share:
                self._latched = self._latched or (
                    HELP,
                    (
                        f"perception unhealthy: {bad:.0%} of results in {cfg.unhealthy_window_s:.0f} s "
                        "were invalid, uncertain or rejected",
                    ),
                )
        blind = self.blind_m()
        if blind and self._following:
            # one row lost, the other followed: slower, and a person is asked only after
            # ONE_ROW_HELP_AFTER_M of a row missing
            rows = _rows_named(r for r in ROWS if r in blind)
            other = [r for r in ROWS if r not in blind]
            far = max(blind.values())
            if far >= cfg.one_row_help_after_m:
                self._latched = self._latched or (
                    HELP,
                    (
                        f"cannot see the {rows} for {far:.1f} m (a long gap or a blocked "
                        "view): check the field and that the robot is in its lane, then resume",
                    ),
                )
            else:
                blind_slow = (
                    f"cannot see the {rows} ({far:.1f} m so far): following the "
                    f"{' and '.join(other) or 'other'} row alone"
                )
                found.append((SLOW, blind_slow))
        elif blind:
            rows = _rows_named(r for r in ROWS if r in self._coast_rows or r in blind)
            far = self.coast_m()  # the stretch, not each row's own gap
            limit = cfg.blind_help_after_line_m if self._coast_line else cfg.blind_help_after_m
            if far >= limit:
                self._latched = self._latched or (
                    HELP,
                    (
                        f"cannot see the {rows} for {far:.1f} m (a gap or a blocked view): "
                        "check that the robot is in its lane, then resume",
                    ),
                )
            else:
                blind_slow = f"cannot see the {rows} ({far:.1f} m so far): coasting on odometry"
                found.append((SLOW, blind_slow))
        if self._latched is not None:
            found.append((self._latched[0], self._latched[1][0]))
        state = max((s for s, _ in found), key=SEVERITY.__getitem__, default=NOMINAL)
        reasons = tuple(r for s, r in found if s == state) or ()
        all_reasons = tuple(r for _, r in sorted(found, key=lambda f: -SEVERITY[f[0]]))
        if state != self._state:
            self.events.append(SafetyEvent(now_s, self._state, state, all_reasons))
            self._state = state
        scale = {NOMINAL: 1.0, SLOW: cfg.slow_speed_scale}.get(state, 0.0)
        if state == SLOW and reasons == (blind_slow,):  # slow only because a row is unseen
            if self._following:
                scale = cfg.one_row_speed_scale
            else:
                scale = cfg.blind_line_speed_scale if self._coast_line else cfg.blind_speed_scale
        return SafetyDecision(state, reasons or all_reasons, scale)

    @property
    def state(self) -> SafetyState:
        return self._state
