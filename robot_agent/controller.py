"""Waypoints → MPC on curvature ρ → PID on yaw rate (paper, supplementary "Model Predictive
Control").

Robot frame: x forward, y left, heading 0. The reference is the lane centre, a straight line
built from the filtered (dL, dR, φ): the robot sits e = (dR − dL)/2 left of the centre with
heading φ to the row, so the line passes through p₀ = (−e sin φ, −e cos φ) with direction
ψ = −φ, and waypoints wpᵢ = p₀ + i·Δs·(cos ψ, sin ψ).

Model (the paper's unicycle in arc length, Euler): xᵢ₊₁ = xᵢ + cos θᵢ Δs,
yᵢ₊₁ = yᵢ + sin θᵢ Δs, θᵢ₊₁ = θᵢ + ρᵢ Δs. Cost over i = 1..N:

    Σ w_d,i d_e,i² + Σ w_φ,i (θᵢ − ψ)² + Σ w_Δρ (ρᵢ − ρᵢ₋₁)²,  |ρᵢ| ≤ 1/R_min

with d_e,i = R_U sin(φ_wp − φ_U) — the signed distance of (xᵢ, yᵢ) from the line through the
waypoints, which for a straight reference is −sin ψ (xᵢ − p₀ₓ) + cos ψ (yᵢ − p₀ᵧ). (The paper
writes the heading error as atan2 of the waypoint increments alone, which is constant; the
robot's own θᵢ must enter, θᵢ − φ_wp.) ρ₋₁ is the curvature applied last step, so the
smoothness term also holds between steps.

θ is linear in ρ exactly (θ = Δs·L·ρ, L lower-triangular ones); only the positions are not.
Each iteration linearises d_e(ρ) around ρ̄ (the previous solution shifted one step, then each
new solution) and solves the QP over ρ alone, warm-started, until the change in ρ is below a
tolerance or an iteration cap. The QP is condensed by hand for OSQP's in-place updates, fast
enough for the 5 ms budget; ``controller_reference`` writes it once more in cvxpy with
Parameters (DPP), the readable reference the tests compare against, and holds the exact
nonlinear optimum (scipy SLSQP) the benchmark measures the gap to. Neither is imported here
until asked for: a robot never needs them, and cvxpy adds 0.3–0.4 s to the import of
``robot_agent.agent`` on the 2-core development machine (`python -X importtime -c "import
robot_agent.agent, cvxpy"`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from robot_agent.box_qp import BoxQp
from robot_agent.estimator import EstimatorState

if TYPE_CHECKING:
    from robot_agent.controller_reference import CvxpyQp

HORIZON = 20  # paper: N = 20
DS_M = 0.2  # paper: Δs = 0.2 m
R_MIN_M = 0.7  # paper: R_min = 0.7 m, so |ρ| ≤ 1/0.7 1/m
W_CROSS_TRACK = 120.0  # paper, supplementary eq. (parameters), i = 1..19
W_CROSS_TRACK_TERMINAL = 1200.0  # i = 20
W_HEADING = 100.0  # i = 1..19
W_HEADING_TERMINAL = 1000.0  # i = 20
W_DELTA_RHO = 1000.0  # every i
MAX_ITERATIONS = 4  # successive linearisations per step
RHO_TOLERANCE = 1e-4  # [1/m] max |Δρ| between iterations that counts as converged


@dataclass(frozen=True)
class MpcConfig:
    horizon: int = HORIZON
    ds_m: float = DS_M
    r_min_m: float = R_MIN_M
    w_cross_track: float = W_CROSS_TRACK
    w_cross_track_terminal: float = W_CROSS_TRACK_TERMINAL
    w_heading: float = W_HEADING
    w_heading_terminal: float = W_HEADING_TERMINAL
    w_delta_rho: float = W_DELTA_RHO
    max_iterations: int = MAX_ITERATIONS
    rho_tolerance: float = RHO_TOLERANCE

    def weights(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        wd = np.full(self.horizon, self.w_cross_track)
        wh = np.full(self.horizon, self.w_heading)
        wd[-1], wh[-1] = self.w_cross_track_terminal, self.w_heading_terminal
        return wd, wh


@dataclass(frozen=True)
class ReferenceLine:
    """The lane centre in the robot frame: through (px, py) with heading psi_rad there, and
    bending with the row's curvature (1/m, positive to the left; 0: the paper's straight
    line). On a curved row a straight reference cuts the corner: its far waypoints lie
    inside the bend."""

    px_m: float
    py_m: float
    psi_rad: float
    curvature_per_m: float = 0.0

    @classmethod
    def from_state(
        cls, heading_rad: float, left_offset_m: float, curvature_per_m: float = 0.0
    ) -> ReferenceLine:
        s, c = math.sin(heading_rad), math.cos(heading_rad)
        return cls(-left_offset_m * s, -left_offset_m * c, -heading_rad, curvature_per_m)

    @classmethod
    def from_estimate(cls, state: EstimatorState, curvature_per_m: float = 0.0) -> ReferenceLine:
        return cls.from_state(state.heading_rad, state.left_offset_m, curvature_per_m)

    def local(
        self, x: NDArray[np.float64], y: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Points in the line's own frame: t along it from (px, py), n to its left."""
        s, c = math.sin(self.psi_rad), math.cos(self.psi_rad)
        dx, dy = x - self.px_m, y - self.py_m
        return c * dx + s * dy, -s * dx + c * dy

    def waypoints(self, n: int, ds_m: float) -> NDArray[np.float64]:
        arc = np.arange(n + 1) * ds_m
        k = self.curvature_per_m
        if k == 0.0:
            t, v = arc, np.zeros(n + 1)
        else:  # along the circle of radius 1/κ tangent at (px, py)
            t, v = np.sin(k * arc) / k, (1.0 - np.cos(k * arc)) / k
        s, c = math.sin(self.psi_rad), math.cos(self.psi_rad)
        return np.stack([self.px_m + c * t - s * v, self.py_m + s * t + c * v], 1)


def rollout(
    rho: NDArray[np.float64], ds_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """States 1..N of the unicycle from the origin under curvatures ρ₀..ρ_{N−1}."""
    theta = np.cumsum(rho) * ds_m  # θ₁..θ_N
    steps = np.concatenate([[0.0], theta[:-1]])  # θ₀..θ_{N−1}: the heading of each step
    return np.cumsum(np.cos(steps)) * ds_m, np.cumsum(np.sin(steps)) * ds_m, theta


def _arc_distance(
    t: NDArray[np.float64], n: NDArray[np.float64], k: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Signed distance (left +) of points (t, n) of the line's frame from the circle of
    curvature κ tangent to the t axis at the origin, and q = κ·|P − C| (C its centre):
    d = (1 − q)/κ, written (2n − κ(t² + n²))/(1 + q) so that κ → 0 gives n exactly."""
    q = np.sqrt((k * t) ** 2 + (1.0 - k * n) ** 2)
    return (2.0 * n - k * (t * t + n * n)) / (1.0 + q), q


def cross_track(
    x: NDArray[np.float64], y: NDArray[np.float64], line: ReferenceLine
) -> NDArray[np.float64]:
    """Signed distance of the points from the reference, left positive."""
    t, n = line.local(x, y)
    if line.curvature_per_m == 0.0:
        return n
    return _arc_distance(t, n, line.curvature_per_m)[0]


def reference_heading(
    x: NDArray[np.float64], y: NDArray[np.float64], line: ReferenceLine
) -> NDArray[np.float64] | float:
    """The reference's direction beside each point: ψ on a straight line, ψ plus the angle
    the arc has turned to the point's foot on a curved one."""
    k = line.curvature_per_m
    if k == 0.0:
        return line.psi_rad
    t, n = line.local(x, y)
    # κ(P − C) = q (sin β, −cos β) for either sign of κ: β, the arc's turn to the foot
    return line.psi_rad + np.arctan2(k * t, 1.0 - k * n)


def _linearise(
    rho: NDArray[np.float64], line: ReferenceLine, ds_m: float, strict_lower: NDArray[np.float64]
) -> tuple[
    NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | float
]:
    """(d_e, ∂d_e/∂ρ, θ₁..θ_N) at ρ in closed form. With αₖ = θₖ − ψ (k = 0..N−1, the
    heading of step k relative to the line), position i = 1..N is Δs Σ_{k<i} (cos θₖ, sin θₖ),
    so d_e,i = Δs Σ_{k<i} sin αₖ + (sin ψ pₓ − cos ψ p_y), and since θₖ depends on ρⱼ for
    j < k with ∂θₖ/∂ρⱼ = Δs: ∂d_e,i/∂ρⱼ = Δs² Σ_{j<k<i} cos αₖ = Δs² (Gᵢ₋₁ − Gⱼ) for j < i − 1,
    G the prefix sums of cos α (zero otherwise).

    On a curved reference (κ ≠ 0) each position's (t, n) in the line's frame enter the arc
    distance d(t, n) (``_arc_distance``), so ∂d_e,i/∂ρⱼ = ∂d/∂n ∂nᵢ/∂ρⱼ + ∂d/∂t ∂tᵢ/∂ρⱼ with
    ∂n/∂ρ as above, ∂t/∂ρ the same with −sin α, ∂d/∂n = (1 − κn)/q and ∂d/∂t = −κt/q; the
    heading reference of each position is the arc's direction at its foot, held fixed over
    one QP (the 4th value: ψ itself on a straight line)."""
    n = len(rho)
    theta = rho.cumsum()  # the method: np.cumsum's wrapper costs more than the sum here
    theta *= ds_m
    alpha = np.empty(n)
    alpha[0] = -line.psi_rad
    np.subtract(theta[:-1], line.psi_rad, out=alpha[1:])
    s, c = math.sin(line.psi_rad), math.cos(line.psi_rad)
    k = line.curvature_per_m
    if k != 0.0:
        gs, gc = np.sin(alpha).cumsum(), np.cos(alpha).cumsum()
        nn = gs * ds_m + (s * line.px_m - c * line.py_m)  # the positions in the line's frame
        tt = gc * ds_m - (c * line.px_m + s * line.py_m)
        de, q = _arc_distance(tt, nn, k)
        d_dn, d_dt = (1.0 - k * nn) / q, -k * tt / q
        jac = d_dn[:, None] * np.subtract.outer(gc, gc) - d_dt[:, None] * np.subtract.outer(gs, gs)
        jac *= strict_lower
        return de, jac, theta, line.psi_rad + np.arctan2(k * tt, 1.0 - k * nn)
    de = np.sin(alpha).cumsum()
    de *= ds_m
    de += s * line.px_m - c * line.py_m
    g = np.cos(alpha).cumsum()
    jac = np.subtract.outer(g, g)
    jac *= strict_lower  # Δs² below the diagonal, 0 elsewhere
    return de, jac, theta, line.psi_rad


def _scaled_strict_lower(n: int, ds_m: float) -> NDArray[np.float64]:
    """Δs² on the strictly lower triangle: the mask (and scale) of the Jacobian."""
    return np.tri(n, k=-1) * (ds_m * ds_m)


def cross_track_jacobian(
    rho: NDArray[np.float64], line: ReferenceLine, ds_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """d_e(ρ̄) and ∂d_e/∂ρ at ρ̄: ∂xᵢ/∂ρⱼ = −Δs² Σ_{j<k<i} sin θₖ (and cos for y)."""
    de, jac, _, _ = _linearise(rho, line, ds_m, _scaled_strict_lower(len(rho), ds_m))
    return de, jac


def _cost(
    de: NDArray[np.float64],
    theta: NDArray[np.float64],
    rho: NDArray[np.float64],
    psi_rad: NDArray[np.float64] | float,
    rho_prev: float,
    wd: NDArray[np.float64],
    wh: NDArray[np.float64],
    w_delta_rho: float,
) -> float:
    dh = theta - psi_rad
    drho = np.empty(len(rho))  # ρᵢ − ρᵢ₋₁ with ρ₋₁ = rho_prev (np.diff's wrapper is slower)
    drho[0] = rho[0] - rho_prev
    np.subtract(rho[1:], rho[:-1], out=drho[1:])
    return float(wd @ (de * de) + wh @ (dh * dh) + w_delta_rho * (drho @ drho))


def nonlinear_cost(
    rho: NDArray[np.float64], line: ReferenceLine, rho_prev: float, config: MpcConfig
) -> float:
    """The supplementary's cost, evaluated exactly (no linearisation)."""
    wd, wh = config.weights()
    x, y, theta = rollout(rho, config.ds_m)
    de = cross_track(x, y, line)
    psi = reference_heading(x, y, line)
    return _cost(de, theta, rho, psi, rho_prev, wd, wh, config.w_delta_rho)


@dataclass(frozen=True)
class MpcResult:
    rho: NDArray[np.float64]  # the planned curvatures [1/m]
    iterations: int
    converged: bool
    solve_ms: float
    status: str
    line: ReferenceLine  # the problem solved: its reference, ρ₋₁ and weights
    rho_prev: float
    config: MpcConfig

    @cached_property
    def cost(self) -> float:
        """The exact nonlinear cost of the plan, evaluated when asked (benchmarks and tests
        do; a control step does not need it, so ``solve_ms`` does not include it)."""
        return nonlinear_cost(self.rho, self.line, self.rho_prev, self.config)

    @property
    def rho_now(self) -> float:
        return float(self.rho[0])


class _OsqpQp:
    """The same QP condensed by hand, ½ρᵀPρ + qᵀρ with box bounds, set up in OSQP once and
    updated in place: with cvxpy's per-solve overhead a step takes p50 6.2 ms (`cropfollow
    bench control --backend cvxpy`), beyond the 5 ms budget; this backend p50 0.47 ms."""

    def __init__(self, config: MpcConfig) -> None:
        import osqp
        from scipy import sparse

        n, ds = config.horizon, config.ds_m
        self.wd, self.wh = config.weights()
        self.lower = np.tril(np.ones((n, n))) * ds
        diff = np.eye(n) - np.eye(n, k=-1)  # (ρᵢ − ρᵢ₋₁), with ρ₋₁ entering through q
        self.fixed = 2.0 * (self.lower.T @ (self.wh[:, None] * self.lower))
        self.fixed += 2.0 * config.w_delta_rho * diff.T @ diff
        self.w_delta_rho = config.w_delta_rho
        self.triu = np.triu_indices(n)
        # CSC of the upper triangle, column by column: the order OSQP's Px update expects
        order = np.lexsort((self.triu[0], self.triu[1]))
        self.rows, self.cols = self.triu[0][order], self.triu[1][order]
        p0 = sparse.csc_matrix((np.ones(len(self.rows)), (self.rows, self.cols)), shape=(n, n))
        limit = 1.0 / config.r_min_m
        self.solver = osqp.OSQP()
        self.solver.setup(
            p0,
            np.zeros(n),
            sparse.identity(n, format="csc"),
            np.full(n, -limit),
            np.full(n, limit),
            eps_abs=1e-9,
            eps_rel=1e-9,
            polishing=False,
            verbose=False,
            max_iter=20000,
        )

    def solve(
        self,
        jac: NDArray[np.float64],
        offset: NDArray[np.float64],
        psi: float | NDArray[np.float64],
        rho_prev: float,
        guess: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64] | None, str]:
        p = self.fixed + 2.0 * jac.T @ (self.wd[:, None] * jac)
        q = 2.0 * jac.T @ (self.wd * offset) - 2.0 * self.lower.T @ (self.wh * psi)
        q[0] -= 2.0 * self.w_delta_rho * rho_prev
        self.solver.update(Px=p[self.rows, self.cols], q=q)
        self.solver.warm_start(x=guess)
        res = self.solver.solve(raise_error=False)
        status = str(res.info.status)
        if res.x is None or not np.all(np.isfinite(res.x)) or "solved" not in status:
            return None, status
        return np.asarray(res.x, dtype=float), "optimal"


class _DenseQp:
    """The condensed QP of ``_OsqpQp`` solved exactly by the dense active-set method of
    ``robot_agent.box_qp``: no solver interface between the step and the maths, the default
    backend (a step p50 and p99 in docs/simulator.md, `cropfollow bench control`)."""

    def __init__(self, config: MpcConfig) -> None:
        n, ds = config.horizon, config.ds_m
        self.wd, self.wh = config.weights()
        self.wd2 = 2.0 * self.wd[:, None]
        lower = np.tril(np.ones((n, n))) * ds
        diff = np.eye(n) - np.eye(n, k=-1)
        self.fixed = 2.0 * (lower.T @ (self.wh[:, None] * lower))
        self.fixed += 2.0 * config.w_delta_rho * diff.T @ diff
        self.heading_q = 2.0 * lower.T @ self.wh  # q's heading term is −ψ times this
        self.heading_qm = 2.0 * lower.T * self.wh[None, :]  # ... and −this @ ψ for a ψ per step
        self.w_delta_rho = config.w_delta_rho
        limit = 1.0 / config.r_min_m
        self.box = BoxQp(np.full(n, -limit), np.full(n, limit))
        # q's terms that do not depend on the linearisation, for the (ψ, ρ₋₁) last seen: the
        # same for every iteration of a control step
        self._q_key: tuple[float, float] | None = None
        self._q_const = np.zeros(n)

    def solve(
        self,
        jac: NDArray[np.float64],
        offset: NDArray[np.float64],
        psi: float | NDArray[np.float64],
        rho_prev: float,
        guess: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64] | None, str]:
        weighted = self.wd2 * jac  # 2 w_d J (wd2 a column)
        p = jac.T @ weighted
        p += self.fixed
        if not isinstance(psi, float):  # a curved reference: a heading per step
            self._q_key = None
            self._q_const = self.heading_qm @ psi
            self._q_const[0] += 2.0 * self.w_delta_rho * rho_prev
        elif self._q_key != (psi, rho_prev):
            self._q_key = (psi, rho_prev)
            self._q_const = psi * self.heading_q
            self._q_const[0] += 2.0 * self.w_delta_rho * rho_prev
        q = offset @ weighted
        q -= self._q_const
        result = self.box.solve(p, q, guess)
        if not result.solved:
            return None, f"box QP not solved in {result.iterations} iterations"
        return result.x, "optimal"


BACKENDS = ("dense", "osqp", "cvxpy")


@dataclass
class Mpc:
    """Successive linearisation around the shifted previous plan; ``solve`` per control step.
    backend "dense" (default) solves the condensed QP exactly with ``robot_agent.box_qp``;
    "osqp" is the same QP in OSQP; "cvxpy" the same problem compiled by cvxpy with
    Parameters (``controller_reference``) — the readable reference that tests compare
    against, imported only when chosen."""

    config: MpcConfig = field(default_factory=MpcConfig)
    backend: str = "dense"

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(
                f"MPC backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}"
            )
        if self.backend == "dense":
            self._qp: _DenseQp | _OsqpQp | CvxpyQp = _DenseQp(self.config)
        elif self.backend == "osqp":
            self._qp = _OsqpQp(self.config)
        else:  # the reference: cvxpy is imported only when it is asked for
            from robot_agent.controller_reference import CvxpyQp

            self._qp = CvxpyQp(self.config)
        self._previous: NDArray[np.float64] | None = None
        self._strict_lower = _scaled_strict_lower(self.config.horizon, self.config.ds_m)

    def reset(self) -> None:
        self._previous = None

    def solve(self, line: ReferenceLine, rho_prev: float = 0.0) -> MpcResult:
        t0 = time.perf_counter()
        cfg, limit = self.config, 1.0 / self.config.r_min_m
        if self._previous is None:
            guess = np.zeros(cfg.horizon)
        else:  # the previous plan, shifted by one step
            guess = np.concatenate([self._previous[1:], self._previous[-1:]])
        rho = np.minimum(np.maximum(guess, -limit), limit)  # np.clip's wrapper costs more
        converged, status, iterations = False, "not solved", 0
        for _ in range(cfg.max_iterations):
            iterations += 1
            de0, jac, _, psi = _linearise(rho, line, cfg.ds_m, self._strict_lower)
            new, status = self._qp.solve(jac, de0 - jac @ rho, psi, rho_prev, rho)
            if new is None:
                break
            new = np.minimum(np.maximum(new, -limit), limit)
            step = float(abs(new - rho).max())
            rho = new
            if step < cfg.rho_tolerance:
                converged = True
                break
        self._previous = rho
        solve_ms = (time.perf_counter() - t0) * 1e3
        return MpcResult(rho, iterations, converged, solve_ms, status, line, rho_prev, cfg)


# ---- low level: yaw-rate PID ------------------------------------------------------------
YAW_KP = 0.8  # for a skid-steer with ~0.12 s yaw lag and ~10% yaw slip (the simulator's body)
YAW_KI = 2.0  # [1/s]
YAW_KD = 0.0
YAW_RATE_LIMIT_RADPS = 1.5  # the drive's command range


@dataclass
class YawRatePid:
    """ω_cmd = ω_ref + Kp e + Ki ∫e + Kd ė, e = ω_ref − ω_gyro (the paper's low-level loop).
    Output limited; the integrator stops while the output is saturated in the direction of
    the error (conditional integration, anti-windup)."""

    kp: float = YAW_KP
    ki: float = YAW_KI
    kd: float = YAW_KD
    limit_radps: float = YAW_RATE_LIMIT_RADPS
    integral: float = 0.0
    _last_error: float | None = None

    def reset(self) -> None:
        self.integral, self._last_error = 0.0, None

    def step(self, reference_radps: float, measured_radps: float, dt_s: float) -> float:
        error = reference_radps - measured_radps
        deriv = 0.0 if self._last_error is None or dt_s <= 0 else (error - self._last_error) / dt_s
        self._last_error = error
        candidate = self.integral + error * dt_s
        raw = reference_radps + self.kp * error + self.ki * candidate + self.kd * deriv
        out = max(-self.limit_radps, min(self.limit_radps, raw))
        if out == raw or (raw > out) != (error > 0):  # not saturated, or error unwinds it
            self.integral = candidate
            raw = reference_radps + self.kp * error + self.ki * self.integral + self.kd * deriv
            out = max(-self.limit_radps, min(self.limit_radps, raw))
        return out
