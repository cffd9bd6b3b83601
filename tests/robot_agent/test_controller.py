"""Waypoints, MPC against an independent exact solver, the cvxpy reference, PID."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.controller import (
    Mpc,
    MpcConfig,
    ReferenceLine,
    YawRatePid,
    cross_track,
    cross_track_jacobian,
    rollout,
)
from robot_agent.controller_reference import exact_optimum

CFG = MpcConfig()


def test_reference_line_puts_the_robot_at_its_offset_and_the_row_at_minus_heading() -> None:
    line = ReferenceLine.from_state(math.radians(12.0), 0.1)  # 10 cm left, turned left 12°
    assert line.psi_rad == pytest.approx(math.radians(-12.0))
    # the robot (origin) is 0.1 m left of the centre line, measured perpendicular to it
    assert cross_track(np.array([0.0]), np.array([0.0]), line)[0] == pytest.approx(0.1)
    wp = line.waypoints(CFG.horizon, CFG.ds_m)
    assert wp.shape == (21, 2)
    assert np.allclose(cross_track(wp[:, 0], wp[:, 1], line), 0.0)  # all on the line
    assert np.allclose(np.hypot(*np.diff(wp, axis=0).T), CFG.ds_m)


@pytest.mark.parametrize(
    ("seed", "heading_deg", "offset_m", "curvature_per_m"),
    # the straight line, and bends of 9 m to the left and 5 m to the right (the arc's
    # Jacobian through the chain rule, docs/control.md)
    [(0, 8.0, -0.07, 0.0), (1, -6.0, 0.05, 1.0 / 9.0), (1, -6.0, 0.05, -1.0 / 5.0)],
)
def test_cross_track_jacobian_matches_finite_differences(
    seed: int, heading_deg: float, offset_m: float, curvature_per_m: float
) -> None:
    rng = np.random.default_rng(seed)
    line = ReferenceLine.from_state(math.radians(heading_deg), offset_m, curvature_per_m)
    rho = rng.normal(0.0, 0.4, CFG.horizon)
    _, jac = cross_track_jacobian(rho, line, CFG.ds_m)
    num = np.zeros_like(jac)
    for j in range(CFG.horizon):
        e = np.zeros(CFG.horizon)
        e[j] = 1e-6
        hi = cross_track(*rollout(rho + e, CFG.ds_m)[:2], line)
        lo = cross_track(*rollout(rho - e, CFG.ds_m)[:2], line)
        num[:, j] = (hi - lo) / 2e-6
    np.testing.assert_allclose(jac, num, atol=1e-8)


@pytest.mark.parametrize(
    ("heading_deg", "left_m"), [(0.0, 0.15), (15.0, 0.0), (-25.0, -0.2), (30.0, 0.25)]
)
def test_mpc_reaches_the_exact_nonlinear_optimum(heading_deg: float, left_m: float) -> None:
    line = ReferenceLine.from_state(math.radians(heading_deg), left_m)
    result = Mpc(CFG).solve(line, rho_prev=0.0)
    assert result.converged and result.status == "optimal"
    _, best = exact_optimum(line, 0.0, CFG, [result.rho, np.zeros(CFG.horizon)])
    assert result.cost <= best * 1.01 + 1e-9  # within 1% of the independent solver
    assert np.all(np.abs(result.rho) <= 1.0 / CFG.r_min_m + 1e-9)


def test_mpc_steers_towards_the_centre() -> None:
    left = Mpc(CFG).solve(ReferenceLine.from_state(0.0, 0.15))  # left of centre: turn right
    right = Mpc(CFG).solve(ReferenceLine.from_state(0.0, -0.15))
    turned = Mpc(CFG).solve(ReferenceLine.from_state(math.radians(20.0), 0.0))
    assert left.rho_now < 0.0 < right.rho_now
    assert left.rho_now == pytest.approx(-right.rho_now, rel=1e-6)
    assert turned.rho_now < 0.0  # heading left of the row: turn back right


def test_curvature_limit_binds_on_a_large_error() -> None:
    cfg = MpcConfig(w_delta_rho=1.0)  # let it be aggressive so that the bound is reached
    result = Mpc(cfg).solve(ReferenceLine.from_state(math.radians(40.0), 0.3))
    assert np.max(np.abs(result.rho)) == pytest.approx(1.0 / cfg.r_min_m, abs=1e-6)
    _, best = exact_optimum(
        ReferenceLine.from_state(math.radians(40.0), 0.3), 0.0, cfg, [result.rho]
    )
    assert result.cost <= best * 1.01


def test_cvxpy_reference_and_osqp_backend_agree() -> None:
    fast, ref = Mpc(CFG, backend="osqp"), Mpc(CFG, backend="cvxpy")
    rho_prev = 0.0
    for heading_deg, left_m in [(10.0, 0.05), (8.0, 0.04), (5.0, 0.02), (-3.0, -0.06)]:
        line = ReferenceLine.from_state(math.radians(heading_deg), left_m)
        a, b = fast.solve(line, rho_prev), ref.solve(line, rho_prev)
        np.testing.assert_allclose(a.rho, b.rho, atol=2e-4)
        assert a.cost == pytest.approx(b.cost, rel=1e-4, abs=1e-8)
        rho_prev = a.rho_now
    with pytest.raises(ValueError, match="backend"):
        Mpc(CFG, backend="ipopt")


def test_smoothness_term_carries_the_last_command() -> None:
    line = ReferenceLine.from_state(0.0, 0.0)  # already on the centre line
    still = Mpc(CFG).solve(line, rho_prev=0.0)
    assert np.allclose(still.rho, 0.0, atol=1e-6)
    moving = Mpc(CFG).solve(line, rho_prev=0.5)
    assert 0.0 < moving.rho_now < 0.5  # eases off the previous curvature rather than jump


def test_pid_tracks_a_lagging_plant_and_does_not_wind_up() -> None:
    pid = YawRatePid()
    omega, dt, lag_s = 0.0, 0.01, 0.15
    for _ in range(300):  # a first-order actuator that only reaches 70% of its command
        cmd = pid.step(0.5, omega, dt)
        omega += (0.7 * cmd - omega) * dt / lag_s
    assert omega == pytest.approx(0.5, abs=0.01)  # the integrator removes the offset
    sat = YawRatePid(limit_radps=0.3)
    for _ in range(500):  # the plant cannot reach 1.0: output saturates
        out = sat.step(1.0, 0.2, dt)
    assert out == pytest.approx(0.3) and sat.integral < 1.0
    # once the reference drops, the output leaves the limit at once (no wound-up integral)
    assert sat.step(0.0, 0.2, dt) < 0.0


def test_dense_backend_is_the_default_and_matches_cvxpy_and_osqp() -> None:
    assert Mpc(CFG).backend == "dense"
    dense, osqp_mpc, ref = Mpc(CFG), Mpc(CFG, backend="osqp"), Mpc(CFG, backend="cvxpy")
    rho_prev = 0.0
    for heading_deg, left_m in [(10.0, 0.05), (8.0, 0.04), (-25.0, 0.2), (30.0, -0.25)]:
        line = ReferenceLine.from_state(math.radians(heading_deg), left_m)
        a, b, c = (
            dense.solve(line, rho_prev),
            osqp_mpc.solve(line, rho_prev),
            ref.solve(line, rho_prev),
        )
        assert a.status == "optimal" and (a.converged, a.iterations) == (b.converged, b.iterations)
        np.testing.assert_allclose(a.rho, b.rho, atol=1e-7)  # OSQP at eps 1e-9
        np.testing.assert_allclose(a.rho, c.rho, atol=2e-4)  # cvxpy's OSQP at eps 1e-8
        assert a.cost == pytest.approx(b.cost, rel=1e-9, abs=1e-12)
        rho_prev = a.rho_now


def test_dense_backend_holds_the_curvature_limit_exactly() -> None:
    cfg = MpcConfig(w_delta_rho=1.0)
    line = ReferenceLine.from_state(math.radians(40.0), 0.3)
    a, b = Mpc(cfg).solve(line), Mpc(cfg, backend="osqp").solve(line)
    limit = 1.0 / cfg.r_min_m
    assert np.max(np.abs(a.rho)) == limit  # on the bound, not a solver tolerance inside it
    np.testing.assert_allclose(a.rho, b.rho, atol=1e-6)
