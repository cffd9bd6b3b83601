"""Reference solvers for the MPC, used by tests and benchmarks only: the QP written in cvxpy
with Parameters (DPP), and the nonlinear problem solved exactly with scipy's SLSQP.

A robot never imports this module (cvxpy is a benchmark-only dependency, pyproject's
``bench`` extra): ``Mpc(backend="cvxpy")`` imports it when that backend is chosen.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from robot_agent.controller import MpcConfig, ReferenceLine, nonlinear_cost


class CvxpyQp:
    """The QP over ρ as a cvxpy Problem with Parameters, compiled once (DPP)."""

    def __init__(self, config: MpcConfig) -> None:
        n, ds = config.horizon, config.ds_m
        wd, wh = config.weights()
        self.rho = cp.Variable(n)
        self.jac = cp.Parameter((n, n))
        self.offset = cp.Parameter(n)  # d_e(ρ̄) − J ρ̄
        self.psi = cp.Parameter(n)  # the reference's heading beside each step
        self.rho_prev = cp.Parameter()
        lower = np.tril(np.ones((n, n))) * ds  # θ₁..θ_N = Δs L ρ
        de = self.jac @ self.rho + self.offset
        dh = lower @ self.rho - self.psi
        drho = cp.hstack([self.rho[0] - self.rho_prev, cp.diff(self.rho)])
        cost = (
            cp.sum(cp.multiply(wd, cp.square(de)))
            + cp.sum(cp.multiply(wh, cp.square(dh)))
            + config.w_delta_rho * cp.sum_squares(drho)
        )
        limit = 1.0 / config.r_min_m
        self.problem = cp.Problem(cp.Minimize(cost), [cp.abs(self.rho) <= limit])
        if not self.problem.is_dpp():
            raise RuntimeError("the MPC problem must be DPP so that it compiles once")

    def solve(
        self,
        jac: NDArray[np.float64],
        offset: NDArray[np.float64],
        psi: float | NDArray[np.float64],
        rho_prev: float,
        guess: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64] | None, str]:
        self.jac.value, self.offset.value = jac, offset
        self.psi.value = np.broadcast_to(np.asarray(psi, float), self.psi.shape).copy()
        self.rho_prev.value = rho_prev
        self.rho.value = guess
        self.problem.solve(solver=cp.OSQP, warm_start=True, eps_abs=1e-8, eps_rel=1e-8)
        value = None if self.rho.value is None else np.asarray(self.rho.value, dtype=float)
        return value, str(self.problem.status)


def exact_optimum(
    line: ReferenceLine, rho_prev: float, config: MpcConfig, starts: list[NDArray[np.float64]]
) -> tuple[NDArray[np.float64], float]:
    """The nonlinear problem solved independently (scipy SLSQP, exact rollout, several starts)."""
    limit = 1.0 / config.r_min_m
    best: tuple[NDArray[np.float64], float] | None = None
    for x0 in starts:
        res = minimize(
            nonlinear_cost,
            np.clip(x0, -limit, limit),
            args=(line, rho_prev, config),
            method="SLSQP",
            bounds=[(-limit, limit)] * config.horizon,
            options={"maxiter": 500, "ftol": 1e-12},
        )
        cost = nonlinear_cost(res.x, line, rho_prev, config)
        if best is None or cost < best[1]:
            best = (np.asarray(res.x), cost)
    assert best is not None
    return best
