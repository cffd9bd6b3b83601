"""The EKF of the paper's supplementary ("IMU Fusion with Extended Kalman Filter").

State s = (dL, dR, φ, ω): distances to the left and right rows [m], heading relative to the
row [rad, counter-clockwise positive], yaw rate [rad/s]. Input u = (v, ω_u): forward speed
from the wheel encoders and yaw rate from the gyro (or, without an IMU, from the encoders'
wheel-speed difference). Process model, per step of Δt:

    dL ← dL − v sin φ Δt
    dR ← dR + v sin φ Δt
    φ  ← φ + ω_u Δt
    ω  ← ω_u

(φ > 0 turns the robot towards the left row, so dL shrinks — DESIGN.md's convention and the
paper's signs agree.) The measurement is the identity on (dL, dR, φ): perception's ratio d
becomes dL = d·W, dR = (1 − d)·W with the lane width W. Its covariance is propagated from
σ_d, σ_W and σ_φ, so that W's uncertainty enters as a pseudo-measurement of dL + dR ≈ W;
without σ from the model the paper's R is used.

A perception result arrives after its capture time (inference latency). The filter keeps a
short history of its predictions, rewinds to the capture time, fuses there and replays the
inputs since, so the result counts for the moment the frame was taken. Mahalanobis gating
(normalised innovation squared against χ²(3)) rejects outliers; after a bound of consecutive
rejections the filter re-initialises from the measurement rather than lock itself out.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

# paper, supplementary: Q and R diagonals for (dL, dR, φ, ω)
PAPER_Q = (0.001, 0.001, 0.01, 0.01)
PAPER_R = (0.05, 0.05, 0.05, 0.5)
PAPER_Q_STEP_S = (
    0.05  # the paper's Q is per filter step; we take that step as the 20 Hz control period
)
LANE_WIDTH_M = 0.76  # corn in 30-inch (0.762 m) rows, as in the paper's fields (DESIGN.md)
LANE_WIDTH_SIGMA_M = 0.03  # row-to-row spacing varies by a few cm along a planted field
GATE_CHI2_3DOF = 16.27  # χ²(3) at 0.999: a correct measurement is rejected once in 1,000
MAX_CONSECUTIVE_REJECTIONS = 5  # then re-initialise from the measurement
HISTORY_S = 1.5  # how far back a late measurement may be fused
INITIAL_SIGMA = (0.2, 0.2, math.radians(20.0), 0.3)  # before the first measurement

ACCEPTED = "accepted"
GATED = "gated"
RESET = "reset_after_rejections"
INITIALISED = "initialised"
TOO_OLD = "too_old"
INVALID = "invalid"


@dataclass(frozen=True)
class EstimatorConfig:
    q_per_step: tuple[float, float, float, float] = PAPER_Q
    q_step_s: float = PAPER_Q_STEP_S
    r_paper: tuple[float, float, float] = PAPER_R[:3]  # used when perception gives no σ
    lane_width_m: float = LANE_WIDTH_M
    lane_width_sigma_m: float = LANE_WIDTH_SIGMA_M
    gate_chi2: float = GATE_CHI2_3DOF
    max_consecutive_rejections: int = MAX_CONSECUTIVE_REJECTIONS
    history_s: float = HISTORY_S
    use_sigma: bool = True  # take R from the model's σ when it has one


@dataclass(frozen=True)
class ControlInput:
    speed_mps: float
    yaw_rate_radps: float


@dataclass(frozen=True)
class Measurement:
    """One perception result; σ are None when the model does not predict them."""

    heading_deg: float
    distance_ratio: float
    sigma_heading_deg: float | None = None
    sigma_ratio: float | None = None


@dataclass(frozen=True)
class EstimatorState:
    stamp_s: float
    d_left_m: float
    d_right_m: float
    heading_rad: float
    yaw_rate_radps: float
    covariance: NDArray[np.float64]
    initialised: bool

    @property
    def heading_deg(self) -> float:
        return math.degrees(self.heading_rad)

    @property
    def lane_width_m(self) -> float:
        return self.d_left_m + self.d_right_m

    @property
    def distance_ratio(self) -> float:
        return self.d_left_m / max(self.lane_width_m, 1e-6)

    @property
    def left_offset_m(self) -> float:
        """How far left of the lane centre the robot is (positive: closer to the left row)."""
        return 0.5 * (self.d_right_m - self.d_left_m)


@dataclass(frozen=True)
class UpdateResult:
    outcome: str  # ACCEPTED, GATED, RESET, INITIALISED, TOO_OLD, INVALID
    nis: float  # normalised innovation squared (nan when not computed)
    innovation: tuple[float, float, float] = (math.nan, math.nan, math.nan)

    @property
    def used(self) -> bool:
        return self.outcome in (ACCEPTED, RESET, INITIALISED)


def wrap(angle_rad: float) -> float:
    """The angle in [-π, π)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def process(x: NDArray[np.float64], u: ControlInput, dt_s: float) -> NDArray[np.float64]:
    """f(s, u): the supplementary's process model."""
    dl, dr, phi, _ = x
    ds = u.speed_mps * math.sin(phi) * dt_s
    return np.array([dl - ds, dr + ds, wrap(phi + u.yaw_rate_radps * dt_s), u.yaw_rate_radps])


def process_jacobian(x: NDArray[np.float64], u: ControlInput, dt_s: float) -> NDArray[np.float64]:
    c = u.speed_mps * math.cos(x[2]) * dt_s
    return np.array(
        [[1.0, 0.0, -c, 0.0], [0.0, 1.0, c, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
    )


_I4 = np.eye(4)
_F_TEMPLATE = np.diag([1.0, 1.0, 1.0, 0.0])  # process_jacobian without its two v cos φ Δt terms


def measurement_vector(m: Measurement, lane_width_m: float) -> NDArray[np.float64]:
    return np.array(
        [
            m.distance_ratio * lane_width_m,
            (1.0 - m.distance_ratio) * lane_width_m,
            math.radians(m.heading_deg),
        ]
    )


def measurement_covariance(m: Measurement, config: EstimatorConfig) -> NDArray[np.float64]:
    """R for z = (dL, dR, φ). From σ: z = (dW, (1 − d)W, φ) propagated from (σ_d, σ_W, σ_φ);
    rank 3 because W is uncertain too, which makes dL + dR ≈ W a pseudo-measurement."""
    if not config.use_sigma or m.sigma_ratio is None or m.sigma_heading_deg is None:
        return np.diag(config.r_paper)
    w, d = config.lane_width_m, m.distance_ratio
    # J Σ Jᵀ with J = [[W, d, 0], [−W, 1 − d, 0], [0, 0, 1]], Σ = diag(σ_d², σ_W², σ_φ²),
    # multiplied out (3x3 products in numpy cost more than the sums at the camera rate)
    ratio_var = (w * m.sigma_ratio) ** 2
    width_var = config.lane_width_sigma_m**2
    r01 = -ratio_var + d * (1.0 - d) * width_var
    return np.array(
        [
            [ratio_var + d * d * width_var, r01, 0.0],
            [r01, ratio_var + (1.0 - d) ** 2 * width_var, 0.0],
            [0.0, 0.0, math.radians(m.sigma_heading_deg) ** 2],
        ]
    )


def measurement_residual(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    y = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    y[2] = wrap(float(y[2]))
    return y


def inverse_3x3(m: NDArray[np.float64]) -> NDArray[np.float64]:
    """The inverse of a 3x3 matrix by cofactors, on Python floats (np.linalg.inv's wrapper
    costs more than the arithmetic at this size); the innovation covariance S it inverts is
    positive definite, so well away from singular."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co_a + b * co_b + c * co_c
    if det == 0.0 or not math.isfinite(det):
        raise ValueError(f"cannot invert a singular 3x3 matrix (det {det}): {m.tolist()}")
    k = 1.0 / det
    return np.array(
        [
            [co_a * k, (c * h - b * i) * k, (b * f - c * e) * k],
            [co_b * k, (a * i - c * g) * k, (c * d - a * f) * k],
            [co_c * k, (b * g - a * h) * k, (a * e - b * d) * k],
        ]
    )


@dataclass
class Ekf:
    """The filter's state x and covariance P, and the EKF's update for the identity
    measurement H = [I₃ 0] on (dL, dR, φ) — filterpy's ``ExtendedKalmanFilter.update``
    (Joseph form) written out for this H, so that H Pᵀ and H P Hᵀ are slices rather than
    products and none of its per-call bookkeeping (copies, likelihood caches) is paid at
    the camera rate. The tests hold it equal to filterpy's."""

    x: NDArray[np.float64]
    P: NDArray[np.float64]

    def innovation(
        self, z: NDArray[np.float64], r: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(y, S): the residual z − Hx (heading wrapped) and its covariance H P Hᵀ + R."""
        return measurement_residual(z, self.x[:3]), self.P[:3, :3] + r

    def update(
        self,
        y: NDArray[np.float64],
        s: NDArray[np.float64],
        r: NDArray[np.float64],
        s_inv: NDArray[np.float64] | None = None,
    ) -> None:
        """K = P Hᵀ S⁻¹; x ← x + K y; P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ (``s_inv``: S⁻¹
        when the caller has it)."""
        k = self.P[:, :3] @ (inverse_3x3(s) if s_inv is None else s_inv)
        self.x = self.x + k @ y
        i_kh = _I4.copy()
        i_kh[:, :3] -= k
        self.P = i_kh @ self.P @ i_kh.T + k @ r @ k.T


@dataclass(frozen=True)
class _Step:
    """One prediction, kept for rewinding; never changed once made (its arrays neither),
    so copies of the estimator share it."""

    stamp_s: float  # time at the start of the step
    x: NDArray[np.float64]  # state at the start
    p: NDArray[np.float64]
    u: ControlInput
    dt_s: float


@dataclass
class Estimator:
    """EKF over (dL, dR, φ, ω) with latency compensation and gating. One verb per direction:
    ``predict(u, dt_s)`` at the control rate, ``update(z, stamp_s)`` per perception result."""

    config: EstimatorConfig = field(default_factory=EstimatorConfig)
    stamp_s: float = 0.0
    _ekf: Ekf = field(init=False, repr=False)
    _history: deque[_Step] = field(init=False, repr=False)
    _rejections: int = field(init=False, default=0)
    _initialised: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        w = self.config.lane_width_m
        self._ekf = Ekf(np.array([w / 2, w / 2, 0.0, 0.0]), np.diag(np.square(INITIAL_SIGMA)))
        self._history = deque()
        # Q per second of prediction: the paper's per-step Q over its step
        self._q_rate = np.diag(self.config.q_per_step) / self.config.q_step_s

    # ---- prediction -------------------------------------------------------------------
    def __deepcopy__(self, memo: dict[int, object]) -> Estimator:
        """An independent copy without copying the history's steps one by one: they are
        immutable and shared, and only the filter's x and P are copied. (The agent keeps
        such copies to rewind to; ``copy.deepcopy`` of every array of 1.5 s of history was
        a fifth of a fast closed-loop run.)"""
        new = copy.copy(self)
        new._ekf = Ekf(self._ekf.x.copy(), self._ekf.P.copy())
        new._history = deque(self._history)
        memo[id(self)] = new
        return new

    def _q(self, dt_s: float) -> NDArray[np.float64]:
        return self._q_rate * dt_s

    def _predict_raw(self, u: ControlInput, dt_s: float) -> None:
        """``process`` and ``process_jacobian`` inlined on Python floats (the same
        operations, so the same numbers): they run at the control rate and on every replay."""
        ekf = self._ekf
        dl, dr, phi, _ = ekf.x.tolist()
        v, w = u.speed_mps, u.yaw_rate_radps
        ds = v * math.sin(phi) * dt_s
        c = v * math.cos(phi) * dt_s
        f = _F_TEMPLATE.copy()
        f[0, 2], f[1, 2] = -c, c
        ekf.x = np.array([dl - ds, dr + ds, wrap(phi + w * dt_s), w])
        ekf.P = f @ ekf.P @ f.T + self._q(dt_s)

    def predict(self, u: ControlInput, dt_s: float) -> EstimatorState:
        if not (dt_s >= 0.0 and math.isfinite(u.speed_mps) and math.isfinite(u.yaw_rate_radps)):
            raise ValueError(f"predict needs dt_s ≥ 0 and finite inputs, got {dt_s}, {u}")
        self._record_and_predict(u, dt_s)
        while self._history and self._history[0].stamp_s < self.stamp_s - self.config.history_s:
            self._history.popleft()
        return self.state

    # ---- update -----------------------------------------------------------------------
    def update(self, m: Measurement, stamp_s: float | None = None) -> UpdateResult:
        """Fuse one perception result measured at ``stamp_s`` (its capture time; default now)."""
        values = (m.heading_deg, m.distance_ratio, m.sigma_heading_deg, m.sigma_ratio)
        if not all(v is None or math.isfinite(v) for v in values) or not (
            -0.5 <= m.distance_ratio <= 1.5
        ):
            return UpdateResult(INVALID, math.nan)
        t = self.stamp_s if stamp_s is None else min(stamp_s, self.stamp_s)
        z = measurement_vector(m, self.config.lane_width_m)
        r = measurement_covariance(m, self.config)
        if not self._initialised:
            self._reset_to(z, r)
            self._initialised = True
            return UpdateResult(INITIALISED, math.nan)
        replay: list[tuple[ControlInput, float]] = []
        if t < self.stamp_s - 1e-9:  # rewind to the capture time
            if not self._history or t < self._history[0].stamp_s - 1e-9:
                return UpdateResult(TOO_OLD, math.nan)
            popped: list[_Step] = []
            while self._history[-1].stamp_s > t + 1e-9:
                popped.append(self._history.pop())
            straddling = self._history.pop()  # the step during which the frame was taken
            popped.reverse()
            self._ekf.x, self._ekf.P = straddling.x.copy(), straddling.p.copy()
            self.stamp_s = straddling.stamp_s
            head_s = t - straddling.stamp_s
            self._record_and_predict(straddling.u, head_s)
            replay = [(straddling.u, straddling.dt_s - head_s)] + [(s.u, s.dt_s) for s in popped]
        result = self._fuse(z, r)
        for u, dt_s in replay:  # the inputs since the capture time, again
            self._record_and_predict(u, dt_s)
        return result

    def _record_and_predict(self, u: ControlInput, dt_s: float) -> None:
        if dt_s <= 1e-12:
            return
        self._history.append(_Step(self.stamp_s, self._ekf.x.copy(), self._ekf.P.copy(), u, dt_s))
        self._predict_raw(u, dt_s)
        self.stamp_s += dt_s

    def _fuse(self, z: NDArray[np.float64], r: NDArray[np.float64]) -> UpdateResult:
        ekf = self._ekf
        y, s = ekf.innovation(z, r)
        s_inv = inverse_3x3(s)
        nis = float(y @ s_inv @ y)
        if nis > self.config.gate_chi2:
            self._rejections += 1
            if self._rejections <= self.config.max_consecutive_rejections:
                return UpdateResult(GATED, nis, tuple(y))
            self._reset_to(z, r)
            return UpdateResult(RESET, nis, tuple(y))
        self._rejections = 0
        ekf.update(y, s, r, s_inv)
        ekf.x[2] = wrap(float(ekf.x[2]))
        return UpdateResult(ACCEPTED, nis, tuple(y))

    def _reset_to(self, z: NDArray[np.float64], r: NDArray[np.float64]) -> None:
        omega = float(self._ekf.x[3])
        p = np.diag(np.square(INITIAL_SIGMA))
        p[:3, :3] = r + np.diag(self.config.q_per_step[:3])
        self._ekf.x = np.array([z[0], z[1], z[2], omega])
        self._ekf.P = p
        self._rejections = 0
        self._history.clear()  # older steps describe a state we no longer believe

    # ---- reading ----------------------------------------------------------------------
    @property
    def consecutive_rejections(self) -> int:
        return self._rejections

    @property
    def state(self) -> EstimatorState:
        x = self._ekf.x
        return EstimatorState(
            self.stamp_s,
            float(x[0]),
            float(x[1]),
            float(x[2]),
            float(x[3]),
            self._ekf.P.copy(),
            self._initialised,
        )
