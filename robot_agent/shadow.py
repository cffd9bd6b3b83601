"""The shadow check: a candidate model runs beside the active one on live frames and never
steers; after enough frames and metres it passes or fails (DESIGN.md, "Model packages and
OTA"; docs/ota.md, "Shadow and probation").

The agent feeds one ``observe`` per frame both models saw: the active model's result, the
candidate's, the EKF's prediction for the frame's capture time before that frame was fused,
the candidate's inference time and the odometer. ``verdict()`` is ``pending`` until both
``min_frames`` frames and ``min_distance_m`` metres are in, then ``pass`` or ``fail``; an
output that is not a number fails at once (no amount of agreement makes up for it).

Checks, over the whole window (robust statistics, so that a few hard frames do not decide):

- outputs: every φ, d and σ finite; φ within safety's ±60°, d within safety's −0.2–1.2 (d
  is dL / (dL + dR) with dL, dR ≥ 0, so 0–1 inside the lane; safety allows a fifth of a lane
  beyond) on all but ``max_out_of_range_share`` of the frames;
- σ (when the model has σ heads): positive, p95 within safety's "the model says it does not
  know" limits, median above a floor (an over-confident model would make the EKF trust it
  blindly and gate the truth);
- agreement with the active model and with the EKF's prediction: median and p95 of |Δφ| and
  |Δd| within thresholds chosen from the measured sim-0.1 ↔ sim-0.2 disagreement, so that a
  much better model, which disagrees with the active one by the active one's own error,
  still passes;
- sign: the candidate's φ and d must not correlate negatively with the active model's.
  Under a robot that steers well the true φ hardly varies (std about 0.5°), so a mirrored
  model (φ → −φ) agrees "on average" about as well as a good one; what gives it away is
  that two models share what the image shows (measured r ≈ +0.4 between sim-0.1 and
  sim-0.2), which a mirror turns into r ≈ −0.4. A much better model with errors of its own
  has r ≈ 0 with the active one, so the threshold lies between 0 and the mirror's;
- life: the candidate's φ and d must vary at all (a constant model has std 0; a perfect
  one still follows the truth's own spread);
- latency: p95 of the candidate's inference within the perception budget, and, when the
  agent gives the active model's times too, within a factor of the active model's on the
  same frames (the median of the per-frame ratios, which one preempted frame does not move;
  a CPU that makes the active model miss the budget too is judged by the factor alone: the
  slowness is the machine's, not the candidate's).

Every threshold is a ``ShadowThresholds`` field whose default is a constant below with its
unit and source (``cropfollow bench shadow``, docs/ota.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from robot_agent.agent import PERCEPTION_LATENCY_S
from robot_agent.ota_types import Verdict
from robot_agent.records import PerceptionResult
from robot_agent.safety import MAX_HEADING_DEG, MAX_SIGMA_HEADING_DEG, MAX_SIGMA_RATIO, RATIO_RANGE

# ---- the window -------------------------------------------------------------------------
MIN_FRAMES = 900  # [frames] 60 s at the camera's 15 FPS; r's standard error ≈ 1/√900 = 0.033
MIN_DISTANCE_M = 30.0  # [m] at 0.6 m/s ~50 s; more than one row's gaps, weeds and shadows

# ---- agreement, from `cropfollow bench shadow --candidate sim-0.1 --frames 40` and
# `--frames 80` (docs/ota.md, 640 and 1,280 frames): the worst sim-0.1 ↔ sim-0.2 figure of
# both directions and both runs × 2, rounded up
MAX_MEDIAN_HEADING_DIFF_DEG = 5.5  # [°] median |φ_candidate − φ_reference| (measured 2.58)
MAX_P95_HEADING_DIFF_DEG = 14.5  # [°] p95 |φ_candidate − φ_reference| (measured 7.03)
MAX_MEDIAN_RATIO_DIFF = 0.07  # [1] median |d_candidate − d_reference| (measured 0.031)
MAX_P95_RATIO_DIFF = 0.19  # [1] p95 |d_candidate − d_reference| (measured 0.094)
# (the reference: the active model, and the EKF's prediction, which lies closer to both)
# Pearson r vs the active model, φ and d: measured sim-0.1 ↔ sim-0.2 r(φ) +0.26 to +0.56,
# the mirrored candidate −0.26 to −0.56, the truth itself (a perfect candidate) 0.00 to 0.42
# vs sim-0.1: half way between the worst perfect candidate and the worst mirror
MIN_CORRELATION = -0.13  # [1]
MIN_HEADING_STD_DEG = 0.2  # [°] the truth's own φ std under either model: 1.0–2.0 (~a fifth)
MIN_RATIO_STD = 0.005  # [1] the truth's own d std 0.023–0.034: about a fifth

# ---- outputs and σ ----------------------------------------------------------------------
MAX_OUT_OF_RANGE_SHARE = 0.01  # [1] frames beyond safety's φ / d range (measured 0 of 1,920)
MIN_MEDIAN_SIGMA_HEADING_DEG = 0.2  # [°] measured 5th percentiles 1.75° and up: a ninth
MIN_MEDIAN_SIGMA_RATIO = 0.003  # [1] measured 5th percentiles 0.031 and up: a tenth
# the median σ (the typical frame) within safety's "the model says it does not know" limits
# (robot_agent.safety): sim-0.1's wide σ (median 5.9°, p95 10.3°) passes, as it should

# ---- latency ----------------------------------------------------------------------------
# the capture → result time the agent's timing is built on (robot_agent.agent, from
# `cropfollow bench perception`: INT8 p95 11.4 ms, plus frame transfer and margin)
MAX_P95_LATENCY_MS = PERCEPTION_LATENCY_S * 1e3  # [ms]
# [1] candidate / active inference time, median over the same frames (`cropfollow bench
# shadow`: the p95 ratio of two networks of one size measured 0.89–1.01)
MAX_LATENCY_RATIO = 2.0


PREDICTION = "the EKF's prediction"


@dataclass(frozen=True)
class ShadowThresholds:
    """How long the shadow watches and what it demands; every default is a constant above."""

    min_frames: int = MIN_FRAMES
    min_distance_m: float = MIN_DISTANCE_M
    max_heading_deg: float = MAX_HEADING_DEG
    ratio_range: tuple[float, float] = RATIO_RANGE
    max_out_of_range_share: float = MAX_OUT_OF_RANGE_SHARE
    max_median_sigma_heading_deg: float = MAX_SIGMA_HEADING_DEG
    max_median_sigma_ratio: float = MAX_SIGMA_RATIO
    min_median_sigma_heading_deg: float = MIN_MEDIAN_SIGMA_HEADING_DEG
    min_median_sigma_ratio: float = MIN_MEDIAN_SIGMA_RATIO
    max_median_heading_diff_deg: float = MAX_MEDIAN_HEADING_DIFF_DEG
    max_p95_heading_diff_deg: float = MAX_P95_HEADING_DIFF_DEG
    max_median_ratio_diff: float = MAX_MEDIAN_RATIO_DIFF
    max_p95_ratio_diff: float = MAX_P95_RATIO_DIFF
    min_correlation: float = MIN_CORRELATION
    min_heading_std_deg: float = MIN_HEADING_STD_DEG
    min_ratio_std: float = MIN_RATIO_STD
    max_p95_latency_ms: float = MAX_P95_LATENCY_MS
    max_latency_ratio: float = MAX_LATENCY_RATIO

    def __post_init__(self) -> None:
        if self.min_frames < 2:
            raise ValueError(f"min_frames must be at least 2, got {self.min_frames}")
        if not self.min_distance_m >= 0.0:
            raise ValueError(f"min_distance_m must be ≥ 0 m, got {self.min_distance_m}")
        if not self.ratio_range[0] < self.ratio_range[1]:
            raise ValueError(
                f"ratio_range must be (low, high) with low < high, got {self.ratio_range}"
            )
        for name in (
            "max_heading_deg",
            "max_median_heading_diff_deg",
            "max_p95_heading_diff_deg",
            "max_median_ratio_diff",
            "max_p95_ratio_diff",
            "max_p95_latency_ms",
            "max_median_sigma_heading_deg",
            "max_median_sigma_ratio",
            "max_latency_ratio",
        ):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


def _finite(*values: float | None) -> bool:
    return all(v is None or math.isfinite(v) for v in values)


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson r; 0 when either side does not vary (a constant says nothing about sign)."""
    sa, sb = float(np.std(a)), float(np.std(b))
    if sa < 1e-12 or sb < 1e-12:
        return 0.0
    return float(np.mean((a - a.mean()) * (b - b.mean())) / (sa * sb))


@dataclass(frozen=True)
class Agreement:
    """|candidate − reference| over the window, for φ (degrees) and d."""

    against: str
    frames: int
    median_heading_deg: float
    p95_heading_deg: float
    median_ratio: float
    p95_ratio: float
    heading_correlation: float
    ratio_correlation: float

    @classmethod
    def of(
        cls,
        against: str,
        cand_h: np.ndarray,
        cand_d: np.ndarray,
        ref_h: np.ndarray,
        ref_d: np.ndarray,
    ) -> Agreement:
        dh, dd = np.abs(cand_h - ref_h), np.abs(cand_d - ref_d)
        return cls(
            against,
            len(dh),
            float(np.median(dh)),
            float(np.percentile(dh, 95)),
            float(np.median(dd)),
            float(np.percentile(dd, 95)),
            correlation(cand_h, ref_h),
            correlation(cand_d, ref_d),
        )


@dataclass
class ShadowJudge:
    """Judges a candidate model from the frames it saw beside the active one.

    ``observe(active, candidate, predicted_heading_deg, predicted_ratio,
    candidate_latency_ms, distance_m, active_latency_ms=None)`` once per frame (the active
    model's time on the same frame, when the agent has it, lets a busy CPU be told from a
    slow model); ``verdict()`` at any time.
    ``predicted_*`` are the EKF's state at the frame's capture time before the frame was
    fused (None while the EKF is not initialised: that frame then counts for everything but
    the comparison with the prediction). ``distance_m`` is an odometer reading; the judge
    sums its increases, so a counter that restarts at a new row is fine.
    """

    thresholds: ShadowThresholds = field(default_factory=ShadowThresholds)
    frames: int = field(init=False, default=0)
    distance_m: float = field(init=False, default=0.0)
    _last_odometer_m: float | None = field(init=False, default=None)
    _failure: str | None = field(init=False, default=None)
    _active: list[tuple[float, float]] = field(init=False, default_factory=list)
    _candidate: list[tuple[float, float]] = field(init=False, default_factory=list)
    _predicted: list[tuple[int, float, float]] = field(init=False, default_factory=list)
    _sigmas: list[tuple[float, float]] = field(init=False, default_factory=list)
    _latency_ms: list[float] = field(init=False, default_factory=list)
    _active_latency_ms: list[float] = field(init=False, default_factory=list)
    _latency_ratios: list[float] = field(init=False, default_factory=list)  # same frame
    _out_of_range: int = field(init=False, default=0)
    _candidate_version: str = field(init=False, default="candidate")
    _active_version: str = field(init=False, default="active")
    _decided: Verdict | None = field(init=False, default=None)

    def observe(
        self,
        active: PerceptionResult,
        candidate: PerceptionResult,
        predicted_heading_deg: float | None,
        predicted_ratio: float | None,
        candidate_latency_ms: float,
        distance_m: float,
        active_latency_ms: float | None = None,
    ) -> None:
        if not math.isfinite(distance_m):
            raise ValueError(f"distance_m must be a finite odometer reading, got {distance_m}")
        if self._last_odometer_m is not None:
            self.distance_m += max(0.0, distance_m - self._last_odometer_m)
        self._last_odometer_m = distance_m
        self.frames += 1
        self._candidate_version = candidate.model_version
        self._active_version = active.model_version
        if self._failure is not None or self._decided is not None:
            return
        t = self.thresholds
        c = candidate
        if not _finite(c.heading_deg, c.distance_ratio, c.sigma_heading_deg, c.sigma_ratio):
            self._failure = (
                f"candidate {c.model_version} gave a non-finite output at frame {self.frames} "
                f"(φ {c.heading_deg}, d {c.distance_ratio}, σ_φ {c.sigma_heading_deg}, "
                f"σ_d {c.sigma_ratio})"
            )
            return
        if (c.sigma_heading_deg is not None and c.sigma_heading_deg <= 0.0) or (
            c.sigma_ratio is not None and c.sigma_ratio <= 0.0
        ):
            self._failure = (
                f"candidate {c.model_version} gave σ ≤ 0 at frame {self.frames} "
                f"(σ_φ {c.sigma_heading_deg}, σ_d {c.sigma_ratio}): the EKF cannot weigh it"
            )
            return
        if not math.isfinite(candidate_latency_ms) or candidate_latency_ms < 0.0:
            raise ValueError(
                f"candidate_latency_ms must be a finite time ≥ 0 ms, got {candidate_latency_ms}"
            )
        self._latency_ms.append(candidate_latency_ms)
        if active_latency_ms is not None and math.isfinite(active_latency_ms):
            self._active_latency_ms.append(active_latency_ms)
            if active_latency_ms > 0.0:
                self._latency_ratios.append(candidate_latency_ms / active_latency_ms)
        if abs(c.heading_deg) > t.max_heading_deg or not (
            t.ratio_range[0] <= c.distance_ratio <= t.ratio_range[1]
        ):
            self._out_of_range += 1
        if c.sigma_heading_deg is not None and c.sigma_ratio is not None:
            self._sigmas.append((c.sigma_heading_deg, c.sigma_ratio))
        if not _finite(active.heading_deg, active.distance_ratio):
            return  # nothing to compare with on this frame
        self._active.append((active.heading_deg, active.distance_ratio))
        self._candidate.append((c.heading_deg, c.distance_ratio))
        if (
            predicted_heading_deg is not None
            and predicted_ratio is not None
            and _finite(predicted_heading_deg, predicted_ratio)
        ):
            self._predicted.append(
                (len(self._candidate) - 1, predicted_heading_deg, predicted_ratio)
            )

    # ---- reading ------------------------------------------------------------------------
    def agreements(self) -> list[Agreement]:
        """The candidate against the active model and against the EKF's prediction (the
        latter only when some frames had a prediction)."""
        out = []
        if len(self._candidate) >= 2:
            cand, act = np.asarray(self._candidate), np.asarray(self._active)
            out.append(
                Agreement.of(
                    f"the active model {self._active_version}",
                    cand[:, 0],
                    cand[:, 1],
                    act[:, 0],
                    act[:, 1],
                )
            )
            if len(self._predicted) >= 2:
                pred = np.asarray(self._predicted)
                idx = pred[:, 0].astype(int)
                out.append(
                    Agreement.of(PREDICTION, cand[idx, 0], cand[idx, 1], pred[:, 1], pred[:, 2])
                )
        return out

    def latency_p95_ms(self) -> float:
        return float(np.percentile(self._latency_ms, 95)) if self._latency_ms else math.nan

    def verdict(self) -> Verdict:
        """Pending until the window is full; then the first pass or fail is final (frames
        observed after it change nothing)."""
        if self._decided is None:
            v = self._judge()
            if v.done:
                self._decided = v
            return v
        return self._decided

    def _judge(self) -> Verdict:
        t = self.thresholds
        name = f"candidate {self._candidate_version}"
        if self._failure is not None:
            return Verdict("fail", self._failure)
        if self.frames < t.min_frames or self.distance_m < t.min_distance_m:
            return Verdict(
                "pending",
                f"shadow: {self.frames} of {t.min_frames} frames, {self.distance_m:.1f} of "
                f"{t.min_distance_m:.1f} m",
            )
        share = self._out_of_range / self.frames
        if share > t.max_out_of_range_share:
            return Verdict(
                "fail",
                f"{name}: {share:.1%} of outputs beyond ±{t.max_heading_deg:.0f}° or d "
                f"{t.ratio_range[0]}–{t.ratio_range[1]} (at most {t.max_out_of_range_share:.1%})",
            )
        if self._sigmas and (s := self._sigma_problem(name)) is not None:
            return Verdict("fail", s)
        if len(self._candidate) < 2:
            return Verdict("fail", f"{name}: the active model gave no usable output to compare")
        act, cand = np.asarray(self._active), np.asarray(self._candidate)
        for k, (what, unit, least) in enumerate(
            (("heading φ", "°", t.min_heading_std_deg), ("ratio d", "", t.min_ratio_std))
        ):
            sc = float(np.std(cand[:, k]))
            if sc < least:
                return Verdict(
                    "fail",
                    f"{name}: its {what} does not move: std {sc:.3g}{unit} over "
                    f"{len(cand)} frames (need ≥ {least:.3g}{unit}; the active model's "
                    f"{float(np.std(act[:, k])):.3g}{unit}): a constant output",
                )
        agreements = self.agreements()
        for a in agreements:
            if (s := self._agreement_problem(name, a)) is not None:
                return Verdict("fail", s)
        if (s := self._latency_problem(name)) is not None:
            return Verdict("fail", s)
        a = agreements[0]
        return Verdict(
            "pass",
            f"{name} passed shadow over {self.frames} frames and {self.distance_m:.1f} m: "
            f"vs {a.against} |Δφ| median {a.median_heading_deg:.2f}° (≤ "
            f"{t.max_median_heading_diff_deg}°), p95 {a.p95_heading_deg:.2f}° (≤ "
            f"{t.max_p95_heading_diff_deg}°), |Δd| median {a.median_ratio:.3f} (≤ "
            f"{t.max_median_ratio_diff}), p95 {a.p95_ratio:.3f} (≤ {t.max_p95_ratio_diff}), "
            f"r(φ) {a.heading_correlation:.2f} (≥ {t.min_correlation}); {self._latency_summary()}",
        )

    def _active_latency_p95_ms(self) -> float | None:
        if not self._active_latency_ms:
            return None
        return float(np.percentile(self._active_latency_ms, 95))

    def _latency_summary(self) -> str:
        t = self.thresholds
        p95, active = self.latency_p95_ms(), self._active_latency_p95_ms()
        text = f"latency p95 {p95:.1f} ms (budget {t.max_p95_latency_ms:.0f} ms"
        if active is not None:
            text += f"; the active model's {active:.1f} ms on the same CPU, at most {t.max_latency_ratio:g}×"
        return text + ")"

    def _latency_problem(self, name: str) -> str | None:
        t = self.thresholds
        p95, active = self.latency_p95_ms(), self._active_latency_p95_ms()
        # The factor is the median of the per-frame ratios: a frame that the scheduler
        # preempted for one model and not the other moves a p95 of few frames by several
        # times (a 6-frame judge on a loaded 2-core box: 7x for the same network) but not it.
        ratio = float(np.median(self._latency_ratios)) if self._latency_ratios else None
        if ratio is not None and ratio > t.max_latency_ratio:
            return (
                f"{name}: inference takes {ratio:.1f}× the active model's time on the same "
                f"frames (median per frame; at most {t.max_latency_ratio:g}×): p95 {p95:.1f} ms "
                f"against {active:.1f} ms"
            )
        if p95 > t.max_p95_latency_ms and (active is None or active <= t.max_p95_latency_ms):
            return (
                f"{name}: inference p95 {p95:.1f} ms exceeds the perception budget "
                f"{t.max_p95_latency_ms:.0f} ms"
            )
        return None

    def _sigma_problem(self, name: str) -> str | None:
        t = self.thresholds
        s = np.asarray(self._sigmas)
        checks = (
            ("σ_φ", s[:, 0], t.max_median_sigma_heading_deg, t.min_median_sigma_heading_deg, "°"),
            ("σ_d", s[:, 1], t.max_median_sigma_ratio, t.min_median_sigma_ratio, ""),
        )
        for what, v, hi, lo, unit in checks:
            med = float(np.median(v))
            if med > hi:
                return (
                    f"{name}: {what} median {med:.3g}{unit} exceeds {hi:.3g}{unit} (safety's "
                    "'the model does not know' limit): it is unsure of the typical frame"
                )
            if med < lo:
                return (
                    f"{name}: {what} median {med:.3g}{unit} is below {lo:.3g}{unit}: "
                    "over-confident, the EKF would trust it blindly"
                )
        return None

    def _agreement_problem(self, name: str, a: Agreement) -> str | None:
        t = self.thresholds
        sign_checks = (("heading φ", a.heading_correlation), ("ratio d", a.ratio_correlation))
        # the EKF's prediction is made of the active model's outputs: its r adds nothing
        for what, r in sign_checks if a.against != PREDICTION else ():
            if r < t.min_correlation:
                mirrored = " (mirrored?)" if r < 0 else ""
                return (
                    f"{name}: its {what} correlates with {a.against} at r = {r:.2f}{mirrored}, "
                    f"need ≥ {t.min_correlation} over {a.frames} frames"
                )
        checks = (
            ("|Δφ| median", a.median_heading_deg, t.max_median_heading_diff_deg, "°"),
            ("|Δφ| p95", a.p95_heading_deg, t.max_p95_heading_diff_deg, "°"),
            ("|Δd| median", a.median_ratio, t.max_median_ratio_diff, ""),
            ("|Δd| p95", a.p95_ratio, t.max_p95_ratio_diff, ""),
        )
        for what, value, limit, unit in checks:
            if value > limit:
                return (
                    f"{name} disagrees with {a.against}: {what} {value:.3g}{unit} exceeds "
                    f"{limit:.3g}{unit} over {a.frames} frames"
                )
        return None
