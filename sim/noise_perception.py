"""A fast stand-in for the perception model: the truth at each frame's capture plus errors
drawn to match the model's measured errors (its evaluation report), so that closed-loop runs
need neither rendering nor inference.

Errors are a two-component Gaussian mixture per output — a core whose median |e| equals the
model's median L1, and a wide component (4× the core) whose share makes the 95th percentile
match the model's p95 — filtered in time by an AR(1) process (neighbouring frames see nearly
the same scene, so a real model's errors are correlated). The reported σ is the core σ
scaled by the component the error came from, as a heteroscedastic model would report.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robot_agent.hardware import CameraFrame
from robot_agent.records import Observation

WIDE_FACTOR = 4.0  # the wide component's σ relative to the core's
FRAME_CORRELATION = 0.6  # AR(1) coefficient of the error between consecutive frames
HALF_NORMAL_MEDIAN = 0.6745  # median of |N(0, 1)|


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
class ErrorModel:
    heading_deg: ErrorComponent
    ratio: ErrorComponent
    source: str

    @classmethod
    def from_metrics(cls, path: Path) -> ErrorModel:
        """From an evaluation report's metrics.json (``cropfollow evaluate``)."""
        data = json.loads(Path(path).read_text())
        try:
            m = data["model_l1"]
            h = ErrorComponent.fit(m["heading_deg"]["median"], m["heading_deg"]["p95"])
            d = ErrorComponent.fit(m["distance_ratio"]["median"], m["distance_ratio"]["p95"])
        except (KeyError, TypeError) as exc:
            raise ValueError(
                f"{path} lacks model_l1.heading_deg / model_l1.distance_ratio median and p95; "
                "give the metrics.json that `cropfollow evaluate` writes"
            ) from exc
        return cls(h, d, str(path))


@dataclass
class NoisePerceiver:
    """Call with a frame event: returns the truth at its capture plus modelled error."""

    world: object  # sim.world.SimWorld (typed loosely: the agent sees only the Protocol)
    model: ErrorModel
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    _state: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def _draw(self, c: ErrorComponent, i: int) -> tuple[float, float]:
        wide = self.rng.uniform() < c.wide_share
        sigma = c.sigma * (WIDE_FACTOR if wide else 1.0)
        a = FRAME_CORRELATION
        self._state[i] = (
            a * self._state[i] + math.sqrt(1 - a * a) * sigma * self.rng.standard_normal()
        )
        return self._state[i], sigma

    def __call__(self, frame: CameraFrame) -> Observation | None:
        truth = self.world.truth(annotation=False)  # type: ignore[attr-defined]
        if not 0.0 < truth.distance_ratio < 1.0:
            return None  # outside the lane: the model's output would be meaningless
        eh, sh = self._draw(self.model.heading_deg, 0)
        ed, sd = self._draw(self.model.ratio, 1)
        return Observation(
            truth.heading_deg + eh, truth.distance_ratio + ed, sh, sd, frame.stamp_s, "noise"
        )
