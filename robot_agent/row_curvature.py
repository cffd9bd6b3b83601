"""The row's curvature, from successive perception results and the robot's own motion.

The robot's heading to the row φ (perception, DESIGN.md: robot yaw less row direction, CCW
positive) and its own yaw ψ (integrated gyro) give the row's direction in a fixed frame,
ψ_row = ψ − φ, at each perception result. The row's curvature is how that direction turns
per metre along the row, κ = dψ_row/ds (1/m, positive to the left), estimated as the
weighted least-squares slope of ψ_row against distance driven over the last ``WINDOW_M``
metres. A constant bias of φ or a slow gyro bias cancel in the slope; the slope's standard
error says how far it can be trusted, and the estimate is shrunk towards a straight row by
κ² / (κ² + se²), so that noise on a straight row does not bend the reference.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

WINDOW_M = 3.0  # design choice: a 9 m radius turns 19° in 3 m, clearly above φ's noise
MIN_SPAN_M = 1.0  # fewer metres of results than this: no estimate (straight)
MAX_CURVATURE_PER_M = 1.0 / 0.7  # paper: R_min = 0.7 m, what the MPC can drive at all
DEFAULT_SIGMA_RAD = math.radians(3.0)  # a result without σ: the network's typical error
# Below this the row counts as straight: over the MPC's 4 m horizon a 1 km radius is 8 mm,
# and the straight reference's solve is about half the curved one's
STRAIGHT_BELOW_PER_M = 1e-3


@dataclass
class RowCurvature:
    window_m: float = WINDOW_M
    min_span_m: float = MIN_SPAN_M
    _s_m: float = 0.0
    _yaw_rad: float = 0.0
    _samples: deque[tuple[float, float, float]] = field(default_factory=deque)  # s, ψ_row, w
    # Running weighted sums over the window (Σw, Σwx, Σwv, Σwx², Σwxv) of x = s − s₀ and
    # v = ψ_row − ψ₀ from an anchor sample, so that the fit costs the same at any window
    # length: control asks for it on every step. Rebuilt from the samples (and re-anchored)
    # once the anchor has left the window, so rounding cannot build up over a long run.
    _anchor: tuple[float, float] | None = None
    _sums: list[float] = field(default_factory=lambda: [0.0] * 5)

    def move(self, ds_m: float, dyaw_rad: float) -> None:
        """The robot's motion since the last call: metres along the row and yaw turned."""
        if not (math.isfinite(ds_m) and math.isfinite(dyaw_rad)):
            raise ValueError(f"motion must be finite, got ds {ds_m}, dyaw {dyaw_rad}")
        self._s_m += max(0.0, ds_m)  # reversing does not unwind the row
        self._yaw_rad += dyaw_rad

    def observe(self, heading_to_row_rad: float, sigma_rad: float | None = None) -> None:
        """A perception result at the current pose."""
        if not math.isfinite(heading_to_row_rad):
            return
        sigma = sigma_rad if sigma_rad is not None and sigma_rad > 0 else DEFAULT_SIGMA_RAD
        sample = (self._s_m, self._yaw_rad - heading_to_row_rad, sigma**-2)
        self._samples.append(sample)
        if self._anchor is None:
            self._anchor = sample[0], sample[1]
        self._add(sample, 1.0)
        while self._samples and self._samples[0][0] < self._s_m - self.window_m:
            self._add(self._samples.popleft(), -1.0)
        if self._anchor[0] < self._s_m - self.window_m:
            self._rebuild()

    def _add(self, sample: tuple[float, float, float], sign: float) -> None:
        assert self._anchor is not None
        x, v, w = sample[0] - self._anchor[0], sample[1] - self._anchor[1], sign * sample[2]
        t = self._sums
        t[0] += w
        t[1] += w * x
        t[2] += w * v
        t[3] += w * x * x
        t[4] += w * x * v

    def _rebuild(self) -> None:
        self._sums = [0.0] * 5
        # the newest sample: the anchor then stays in the window for a whole window's length
        self._anchor = (self._samples[-1][0], self._samples[-1][1]) if self._samples else None
        for sample in self._samples:
            self._add(sample, 1.0)

    def reset(self) -> None:
        """A person moved the robot (an intervention): what came before says nothing now."""
        self._samples.clear()
        self._rebuild()

    def estimate(self) -> tuple[float, float]:
        """(κ in 1/m, its standard error); (0, inf) without enough span of results."""
        if len(self._samples) < 3 or self._samples[-1][0] - self._samples[0][0] < self.min_span_m:
            return 0.0, math.inf
        sw, swx, swv, swxx, swxv = self._sums
        sxx = swxx - swx * swx / sw
        if sxx <= 0.0:
            return 0.0, math.inf
        return (swxv - swx * swv / sw) / sxx, math.sqrt(1.0 / sxx)

    @property
    def curvature_per_m(self) -> float:
        """The curvature the reference should follow: the estimate shrunk by its noise and
        held within what the MPC can drive."""
        k, se = self.estimate()
        if not math.isfinite(se):
            return 0.0
        shrunk = k * k * k / (k * k + se * se) if k != 0.0 else 0.0
        if abs(shrunk) < STRAIGHT_BELOW_PER_M:
            return 0.0
        return max(-MAX_CURVATURE_PER_M, min(MAX_CURVATURE_PER_M, shrunk))
