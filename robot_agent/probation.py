"""The probation watch: the first metres and minutes a new model steers are watched, and a
breach sends the robot back to the previous model at once (DESIGN.md, "Model packages and
OTA"; docs/ota.md, "Shadow and probation").

The agent feeds what happens while the new model steers:

- ``observe_frame(result, outcome, stamp_s=None)``: each perception result of the new model
  and what the estimator made of it (``robot_agent.estimator``'s outcome: ``accepted``,
  ``gated``, ``reset_after_rejections``, ``initialised``, ``too_old``, ``invalid``; None when
  safety refused the output before the estimator saw it);
- ``observe_safety_stop(stamp_s, state, reasons)``: a safety state change to ``stop``,
  ``help`` or ``estop`` with its reasons;
- ``observe_intervention(stamp_s, cause)``: a person had to step in;
- ``observe_distance(odometer_m, stamp_s)``: the odometer (the watch sums its increases, so
  a counter that restarts at a new row is fine), and the clock.

``verdict()``: ``fail`` at the first breach (latched, with the reason), ``pass`` once both
``min_distance_m`` and ``min_duration_s`` are behind it (and at least one window of frames
was watched) without one, else ``pending``.

Breaches, over a rolling window of the last ``window_frames`` results (so a model that
degrades after a while is caught, not averaged away):

- rejections: the share the EKF's Mahalanobis gate rejected (gated, or the reset after too
  many in a row) above ``max_rejection_share``;
- health: the share of outputs that safety refuses (not finite, φ beyond ±60°, d beyond
  −0.2–1.2) above ``max_invalid_share``;
- σ: the share of results whose σ is beyond safety's "the model says it does not know"
  limits above ``max_unconfident_share``;

and, counted over the whole probation: safety stops the model caused (``help``: perception
unhealthy; ``stop`` with a reason about perception: no usable result) above
``max_perception_stops``, interventions above ``max_interventions``. An operator's e-stop
and a sensor's fault (camera, IMU, encoders) are not the model's doing: recorded in
``ignored_stops``, never a breach.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from robot_agent.estimator import GATED, INVALID, RESET
from robot_agent.ota_types import Verdict
from robot_agent.records import PerceptionResult
from robot_agent.safety import MAX_SIGMA_HEADING_DEG, MAX_SIGMA_RATIO, output_problem

MIN_DISTANCE_M = 50.0  # [m] about two of the simulator's rows, 85 s at 0.6 m/s
MIN_DURATION_S = 300.0  # [s] five minutes, row ends and turns included
WINDOW_FRAMES = 150  # [frames] 10 s at the camera's 15 FPS
# The EKF's gate is χ²(3) at 0.999: a consistent model is rejected once in 1,000 results.
# Measured with sim-0.2 steering: `cropfollow sim run --scenario late-weeds-occlusion
# --perception model --distance 60` 0 of 1,555 results gated, `cropfollow bench shadow` 0 of
# 624 (docs/ota.md): 95% upper bound 3 / 2,179 = 0.14%. A tenth of the window is 100× the
# gate's own rate and 70× that bound, and far below safety's help latch (80% unhealthy).
MAX_REJECTION_SHARE = 0.10  # [1] of the window
MAX_INVALID_SHARE = 0.05  # [1] of the window (measured: 0 of 640 refused, bench shadow)
# σ beyond safety's limits (8°, 0.12): measured sim-0.2 σ_φ p99 5.9°, σ_d p99 0.079, so
# under 1% of frames; a fifth of the window is what a model that has lost the row shows
# (safety asks for help at 80% over 2 s)
MAX_UNCONFIDENT_SHARE = 0.20  # [1] of the window
MAX_PERCEPTION_STOPS = 0  # a safety stop for perception during probation is a breach
# ≥ 2,711 m per intervention measured (docs/control.md): a good model meets one in the first
# 50 m with probability ≤ 1.8%; a model that meets one is not kept on that evidence
MAX_INTERVENTIONS = 0

# a stop whose reason names perception is the model's doing (robot_agent.safety's reasons)
PERCEPTION_WORD = "perception"


@dataclass(frozen=True)
class ProbationConfig:
    """How long a new model is watched and what breaks its probation; every default is a
    constant above with its unit and source."""

    min_distance_m: float = MIN_DISTANCE_M
    min_duration_s: float = MIN_DURATION_S
    window_frames: int = WINDOW_FRAMES
    max_rejection_share: float = MAX_REJECTION_SHARE
    max_invalid_share: float = MAX_INVALID_SHARE
    max_unconfident_share: float = MAX_UNCONFIDENT_SHARE
    max_sigma_heading_deg: float = MAX_SIGMA_HEADING_DEG
    max_sigma_ratio: float = MAX_SIGMA_RATIO
    max_perception_stops: int = MAX_PERCEPTION_STOPS
    max_interventions: int = MAX_INTERVENTIONS

    def __post_init__(self) -> None:
        if not (self.min_distance_m >= 0.0 and self.min_duration_s >= 0.0):
            raise ValueError(
                f"min_distance_m and min_duration_s must be ≥ 0, got {self.min_distance_m} m, "
                f"{self.min_duration_s} s"
            )
        if self.window_frames < 1:
            raise ValueError(f"window_frames must be at least 1, got {self.window_frames}")
        for name in ("max_rejection_share", "max_invalid_share", "max_unconfident_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a share in 0–1, got {getattr(self, name)}")
        if self.max_perception_stops < 0 or self.max_interventions < 0:
            raise ValueError("max_perception_stops and max_interventions must be ≥ 0")


@dataclass(frozen=True)
class _FrameFlags:
    rejected: bool
    invalid: bool
    unconfident: bool


@dataclass
class ProbationWatch:
    """Watches a newly activated model; see the module's notes for the API."""

    config: ProbationConfig = field(default_factory=ProbationConfig)
    start_s: float | None = None  # the activation's time; None: the first observation's
    model_version: str = "the new model"
    frames: int = field(init=False, default=0)
    distance_m: float = field(init=False, default=0.0)
    interventions: int = field(init=False, default=0)
    perception_stops: int = field(init=False, default=0)
    ignored_stops: list[str] = field(init=False, default_factory=list)
    _now_s: float | None = field(init=False, default=None)
    _last_odometer_m: float | None = field(init=False, default=None)
    _window: deque[_FrameFlags] = field(init=False, default_factory=deque)
    _failure: str | None = field(init=False, default=None)
    _passed: str | None = field(init=False, default=None)

    # ---- observations ---------------------------------------------------------------------
    def _tick(self, stamp_s: float | None) -> None:
        if stamp_s is None:
            return
        if not math.isfinite(stamp_s):
            raise ValueError(f"stamp_s must be a finite monotonic time, got {stamp_s}")
        if self.start_s is None:
            self.start_s = stamp_s
        self._now_s = stamp_s if self._now_s is None else max(self._now_s, stamp_s)

    def observe_frame(
        self, result: PerceptionResult, outcome: str | None, stamp_s: float | None = None
    ) -> None:
        """One result of the new model and the estimator's outcome for it (None: refused
        before the estimator). ``stamp_s`` defaults to the result's capture time."""
        self._tick(result.stamp_s if stamp_s is None else stamp_s)
        self.model_version = result.model_version
        self.frames += 1
        if self._done:
            return
        cfg = self.config
        problem = output_problem(
            result.heading_deg, result.distance_ratio, result.sigma_heading_deg, result.sigma_ratio
        )
        invalid = problem is not None or outcome == INVALID
        unconfident = not invalid and (
            (
                result.sigma_heading_deg is not None
                and result.sigma_heading_deg > cfg.max_sigma_heading_deg
            )
            or (result.sigma_ratio is not None and result.sigma_ratio > cfg.max_sigma_ratio)
        )
        self._window.append(_FrameFlags(outcome in (GATED, RESET), invalid, unconfident))
        while len(self._window) > cfg.window_frames:
            self._window.popleft()
        if len(self._window) == cfg.window_frames:
            self._check_window()
        self._check_done()

    def observe_safety_stop(self, stamp_s: float, state: str, reasons: Sequence[str]) -> None:
        """A safety state change to stop, help or estop (robot_agent.safety's states)."""
        self._tick(stamp_s)
        if self._done:
            return
        why = "; ".join(reasons) or state
        if state == "help" or (state == "stop" and any(PERCEPTION_WORD in r for r in reasons)):
            self.perception_stops += 1
            if self.perception_stops > self.config.max_perception_stops:
                self._fail(
                    f"safety stopped the robot ({state}: {why}) — {self.perception_stops} "
                    f"perception stop(s), at most {self.config.max_perception_stops} allowed"
                )
        else:
            self.ignored_stops.append(f"{state}: {why}")

    def observe_intervention(self, stamp_s: float, cause: str) -> None:
        """A person had to step in (``cause``: the wire's InterventionCause or a note)."""
        self._tick(stamp_s)
        if self._done:
            return
        self.interventions += 1
        if self.interventions > self.config.max_interventions:
            self._fail(
                f"intervention ({cause}) after {self.distance_m:.1f} m — {self.interventions} "
                f"intervention(s), at most {self.config.max_interventions} allowed"
            )

    def observe_distance(self, odometer_m: float, stamp_s: float) -> None:
        if not math.isfinite(odometer_m):
            raise ValueError(f"odometer_m must be a finite reading in metres, got {odometer_m}")
        self._tick(stamp_s)
        if self._last_odometer_m is not None:
            self.distance_m += max(0.0, odometer_m - self._last_odometer_m)
        self._last_odometer_m = odometer_m
        if not self._done:
            self._check_done()

    # ---- judging --------------------------------------------------------------------------
    @property
    def _done(self) -> bool:
        return self._failure is not None or self._passed is not None

    @property
    def elapsed_s(self) -> float:
        if self.start_s is None or self._now_s is None:
            return 0.0
        return max(0.0, self._now_s - self.start_s)

    def _fail(self, why: str) -> None:
        self._failure = (
            f"probation of {self.model_version} broken after {self.distance_m:.1f} m and "
            f"{self.elapsed_s:.0f} s: {why}"
        )

    def _check_window(self) -> None:
        cfg, n = self.config, len(self._window)
        checks = (
            (
                sum(f.rejected for f in self._window),
                cfg.max_rejection_share,
                "of its results rejected by the EKF's innovation gate",
            ),
            (
                sum(f.invalid for f in self._window),
                cfg.max_invalid_share,
                "of its outputs unusable (not finite or out of range)",
            ),
            (
                sum(f.unconfident for f in self._window),
                cfg.max_unconfident_share,
                f"of its results with σ beyond {cfg.max_sigma_heading_deg:g}° / "
                f"{cfg.max_sigma_ratio:g}",
            ),
        )
        for count, limit, what in checks:
            if count / n > limit:
                self._fail(
                    f"{count} of the last {n} frames ({count / n:.0%}) {what}, at most {limit:.0%}"
                )
                return

    def _check_done(self) -> None:
        cfg = self.config
        if (
            self.distance_m >= cfg.min_distance_m
            and self.elapsed_s >= cfg.min_duration_s
            and self.frames >= cfg.window_frames
        ):
            self._passed = (
                f"probation of {self.model_version} passed: {self.distance_m:.1f} m and "
                f"{self.elapsed_s:.0f} s, {self.frames} frames, {self.interventions} "
                f"interventions, {self.perception_stops} perception stops"
            )

    def verdict(self) -> Verdict:
        if self._failure is not None:
            return Verdict("fail", self._failure)
        if self._passed is not None:
            return Verdict("pass", self._passed)
        cfg = self.config
        return Verdict(
            "pending",
            f"probation: {self.distance_m:.1f} of {cfg.min_distance_m:.0f} m, "
            f"{self.elapsed_s:.0f} of {cfg.min_duration_s:.0f} s, {self.frames} frames",
        )
