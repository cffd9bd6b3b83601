"""A fast stand-in for the perception model: the truth at each frame's capture plus errors
drawn to match the model's measured errors (its evaluation report), so that closed-loop runs
need neither rendering nor inference.

Errors are a two-component Gaussian mixture per output — a core whose median |e| equals the
model's median L1, and a wide component (4× the core) whose share makes the 95th percentile
match the model's p95 — filtered in time by an AR(1) process (neighbouring frames see nearly
the same scene, so a real model's errors are correlated). The reported σ is the core σ
scaled by the component the error came from, as a heteroscedastic model would report.

A conditional model (``cropfollow sim fit-errors``, ``sim.error_fit``) holds such a mixture per
crop, growth stage and frame condition (``sim.error_conditions``: a leaf over the lens, a
gap in a lane row in view, a weedy lane, clear), fitted to the network's own errors on rendered frames, with the
bias of its errors (a network can sit a steady few centimetres to one side) and the σ it
actually reported on its near and its far misses — so that a network that stays confident in
a gap is modelled as confident. A frame whose (crop, stage, condition) was not fitted on
``MIN_BIN_FRAMES`` frames uses (crop, stage) over all conditions, then the overall errors.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot_agent.hardware import CameraFrame
from robot_agent.records import Observation
from sim.error_conditions import CONDITIONS, FrameConditions

WIDE_FACTOR = 4.0  # the wide component's σ relative to the core's
FRAME_CORRELATION = 0.6  # AR(1) coefficient of the error between consecutive frames
HALF_NORMAL_MEDIAN = 0.6745  # median of |N(0, 1)|
MIN_BIN_FRAMES = 40  # fewer frames than this fit no p95 worth using: the bin falls back
CONDITIONAL_FORMAT = 1  # the "conditional" block's format in a metrics file


def _tail(t: float, sigma: float) -> float:
    """P(|e| > t) for e ~ N(0, σ²)."""
    return math.erfc(t / (sigma * math.sqrt(2.0)))


@dataclass(frozen=True)
class ErrorComponent:
    sigma: float  # core σ
    wide_share: float  # probability of the wide component

    @classmethod
    def fit(cls, median_l1: float, p95_l1: float) -> ErrorComponent:
        """σ and the wide share p such that the mixture's median and 95th percentile of |e|
        are the model's: P(|e| > t) = (1 − p)·T(t/σ) + p·T(t/4σ), T the two-sided Gaussian
        tail. Alternates p from the p95 (closed form) and σ from the median (bisection)."""
        if not (median_l1 > 0 and p95_l1 >= median_l1):
            raise ValueError(f"need 0 < median ≤ p95, got {median_l1}, {p95_l1}")

        def tail(t: float, sigma: float, share: float) -> float:
            return (1 - share) * _tail(t, sigma) + share * _tail(t, WIDE_FACTOR * sigma)

        sigma, share = median_l1 / HALF_NORMAL_MEDIAN, 0.0
        for _ in range(30):
            core, wide = _tail(p95_l1, sigma), _tail(p95_l1, WIDE_FACTOR * sigma)
            share = (0.05 - core) / (wide - core) if wide > core else 0.0
            share = min(max(share, 0.0), 0.5)
            lo, hi = 1e-9, median_l1 / HALF_NORMAL_MEDIAN
            for _ in range(60):  # the median falls as σ falls: bisect for tail = 0.5
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if tail(median_l1, mid, share) < 0.5 else (lo, mid)
            sigma = 0.5 * (lo + hi)
        return cls(sigma, share)


@dataclass(frozen=True)
class OutputErrors:
    """One output's errors in one bin: the mixture of |e − bias|, the bias, and the σ the
    network reported on frames the core explains and on the rest (None: report the
    mixture's own σ, as the unconditional model does)."""

    errors: ErrorComponent
    bias: float = 0.0
    sigma_core: float | None = None
    sigma_wide: float | None = None
    correlation_s: float | None = None  # AR(1) time constant; None: FRAME_CORRELATION a frame

    @classmethod
    def from_dict(cls, d: dict[str, float | None]) -> OutputErrors:
        med, p95 = d["median"], d["p95"]
        if med is None or p95 is None:
            raise ValueError("median and p95 must be numbers")
        return cls(
            ErrorComponent.fit(float(med), float(max(p95, med))),
            float(d.get("bias") or 0.0),
            None if d.get("sigma_core") is None else float(d["sigma_core"]),  # type: ignore[arg-type]
            None if d.get("sigma_wide") is None else float(d["sigma_wide"]),  # type: ignore[arg-type]
            None if d.get("correlation_s") is None else float(d["correlation_s"]),  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class BinErrors:
    heading_deg: OutputErrors
    ratio: OutputErrors
    frames: int = 0


BinKey = tuple[str, str, str]  # crop, growth stage, condition ("*": any)


@dataclass(frozen=True)
class ErrorModel:
    heading_deg: ErrorComponent
    ratio: ErrorComponent
    source: str
    bins: dict[BinKey, BinErrors] = field(default_factory=dict)  # empty: unconditional

    @property
    def conditional(self) -> bool:
        return bool(self.bins)

    def describe(self) -> str:
        """What the model is, in words, for reports."""
        if not self.bins:
            return f"the network's overall median and p95 errors ({self.source})"
        fitted = sorted({k for k in self.bins if k[2] != "*"})
        frames = sum(self.bins[k].frames for k in fitted)
        return (
            f"the network's errors fitted per crop, growth stage and condition "
            f"({len(fitted)} bins, {frames} rendered frames; {self.source})"
        )

    @property
    def occlusion_fitted(self) -> bool:
        """Whether the fit had the ``occluded`` condition (fits before it did not: their
        frames with a leaf over the lens were binned by the rows and weeds alone)."""
        return any(k[2] == "occluded" for k in self.bins)

    @property
    def overall(self) -> BinErrors:
        return BinErrors(OutputErrors(self.heading_deg), OutputErrors(self.ratio))

    def for_frame(self, crop: str, stage: str, condition: str) -> BinErrors:
        for key in ((crop, stage, condition), (crop, stage, "*")):
            b = self.bins.get(key)
            if b is not None and b.frames >= MIN_BIN_FRAMES:
                return b
        return self.overall

    @classmethod
    def from_metrics(cls, path: Path) -> ErrorModel:
        """From an evaluation report's metrics.json (``cropfollow evaluate``), or a fitted
        conditional model (``cropfollow sim fit-errors``: the same ``model_l1`` and a
        ``conditional`` block)."""
        data = json.loads(Path(path).read_text())
        try:
            m = data["model_l1"]
            h = ErrorComponent.fit(m["heading_deg"]["median"], m["heading_deg"]["p95"])
            d = ErrorComponent.fit(m["distance_ratio"]["median"], m["distance_ratio"]["p95"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"{path} lacks model_l1.heading_deg / model_l1.distance_ratio median and p95; "
                "give the metrics.json that `cropfollow evaluate` writes"
            ) from exc
        bins: dict[BinKey, BinErrors] = {}
        block = data.get("conditional")
        if block is not None:
            try:
                if block["format"] != CONDITIONAL_FORMAT:
                    raise ValueError(f"format {block['format']!r}, this reader reads 1")
                for b in block["bins"]:
                    key = (str(b["crop"]), str(b["growth_stage"]), str(b["condition"]))
                    if key[2] not in (*CONDITIONS, "*"):
                        raise ValueError(f"condition {key[2]!r} is not one of {CONDITIONS}")
                    bins[key] = BinErrors(
                        OutputErrors.from_dict(b["heading_deg"]),
                        OutputErrors.from_dict(b["distance_ratio"]),
                        int(b["frames"]),
                    )
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(
                    f"{path}: its conditional error model cannot be read ({exc}); fit it again "
                    "with `cropfollow sim fit-errors`"
                ) from exc
        return cls(h, d, str(path), bins)


@dataclass
class NoisePerceiver:
    """Call with a frame event: returns the truth at its capture plus modelled error."""

    world: object  # sim.world.SimWorld (typed loosely: the agent sees only the Protocol)
    model: ErrorModel
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    _state: list[float] = field(default_factory=lambda: [0.0, 0.0])
    # the frame's condition now (default: sim.error_conditions.FrameConditions of the world)
    conditions: Callable[[], str] | None = None
    conditions_seen: dict[str, int] = field(default_factory=dict)  # frames per condition
    _overall: BinErrors | None = None
    _last_stamp_s: float | None = None
    _dt_s: float = 0.0  # since the previous frame

    def _draw(self, out: OutputErrors, i: int) -> tuple[float, float]:
        c = out.errors
        wide = self.rng.uniform() < c.wide_share
        sigma = c.sigma * (WIDE_FACTOR if wide else 1.0)
        if out.correlation_s is None:
            a = FRAME_CORRELATION
        else:  # the errors' own persistence, at whatever rate frames come
            a = math.exp(-self._dt_s / out.correlation_s) if out.correlation_s > 0 else 0.0
        self._state[i] = (
            a * self._state[i] + math.sqrt(1 - a * a) * sigma * self.rng.standard_normal()
        )
        reported = out.sigma_wide if wide else out.sigma_core
        return out.bias + self._state[i], sigma if reported is None else reported

    def __call__(self, frame: CameraFrame) -> Observation | None:
        truth = self.world.truth(annotation=False)  # type: ignore[attr-defined]
        if not 0.0 < truth.distance_ratio < 1.0:
            return None  # outside the lane: the model's output would be meaningless
        last, self._last_stamp_s = self._last_stamp_s, frame.stamp_s
        self._dt_s = 0.0 if last is None else max(0.0, frame.stamp_s - last)
        if self.model.conditional:
            if self.conditions is None:
                self.conditions = FrameConditions(  # type: ignore[arg-type]
                    self.world, occlusion=self.model.occlusion_fitted
                )
            condition = self.conditions()
            self.conditions_seen[condition] = self.conditions_seen.get(condition, 0) + 1
            crop = self.world.scenario.crop  # type: ignore[attr-defined]
            errors = self.model.for_frame(crop.kind, crop.growth_stage, condition)
        else:
            if self._overall is None:
                self._overall = self.model.overall
            errors = self._overall
        eh, sh = self._draw(errors.heading_deg, 0)
        ed, sd = self._draw(errors.ratio, 1)
        return Observation(
            truth.heading_deg + eh, truth.distance_ratio + ed, sh, sd, frame.stamp_s, "noise"
        )
