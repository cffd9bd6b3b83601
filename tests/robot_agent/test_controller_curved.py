"""A curved reference: the lane centre bends with the row, the MPC follows the bend instead of
cutting it, and the backends and the exact solver agree on it as on a straight line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.controller import (
    Mpc,
    MpcConfig,
    ReferenceLine,
    cross_track,
    reference_heading,
    rollout,
)
from robot_agent.controller_reference import exact_optimum

CFG = MpcConfig()


@pytest.mark.parametrize("radius_m", [9.0, -9.0, 2.0])
def test_waypoints_lie_on_the_arc_and_distances_are_to_the_circle(radius_m: float) -> None:
    k = 1.0 / radius_m
    line = ReferenceLine.from_state(math.radians(10.0), 0.08, k)
    wp = line.waypoints(CFG.horizon, CFG.ds_m)
    np.testing.assert_allclose(cross_track(wp[:, 0], wp[:, 1], line), 0.0, atol=1e-12)
    np.testing.assert_allclose(
        np.hypot(*np.diff(wp, axis=0).T),
        2 * abs(radius_m) * math.sin(CFG.ds_m / (2 * abs(radius_m))),
        rtol=1e-12,
    )  # chords of Δs of arc
    # the direction beside each waypoint turns by Δs·κ a step
    psi = reference_heading(wp[:, 0], wp[:, 1], line)
    np.testing.assert_allclose(np.diff(psi), CFG.ds_m * k, atol=1e-12)
    # the robot (origin) is 8 cm left of the centre, as on a straight line
    assert cross_track(np.zeros(1), np.zeros(1), line)[0] == pytest.approx(0.08)
    # a point 0.1 m inside/outside the circle, measured from its centre, is 0.1 m off
    s, c = math.sin(line.psi_rad), math.cos(line.psi_rad)
    centre = np.array([line.px_m - s / k, line.py_m + c / k])
    for r in (abs(radius_m) - 0.1, abs(radius_m) + 0.1):
        p = centre + r * np.array([math.cos(0.3), math.sin(0.3)])
        want = (abs(radius_m) - r) * (1.0 if k > 0 else -1.0)
        assert cross_track(p[:1], p[1:], line)[0] == pytest.approx(want, abs=1e-12)


def test_a_straight_reference_is_the_limit_of_a_gentle_curve() -> None:
    straight = ReferenceLine.from_state(math.radians(5.0), -0.04)
    gentle = ReferenceLine.from_state(math.radians(5.0), -0.04, 1e-9)
    x, y, _ = rollout(np.full(CFG.horizon, 0.3), CFG.ds_m)
    np.testing.assert_allclose(cross_track(x, y, gentle), cross_track(x, y, straight), atol=1e-8)


def test_on_a_9_m_bend_the_plan_follows_it_and_a_straight_line_would_cut_it() -> None:
    k = 1.0 / 9.0
    curved = Mpc(CFG).solve(ReferenceLine.from_state(0.0, 0.0, k), rho_prev=k)
    assert curved.converged
    # the arc's own curvature, give or take what the Euler model's lag needs
    assert curved.rho.mean() == pytest.approx(k, rel=0.03)
    np.testing.assert_allclose(curved.rho, k, atol=0.015)
    x, y, _ = rollout(curved.rho, CFG.ds_m)
    assert np.max(np.abs(cross_track(x, y, ReferenceLine.from_state(0.0, 0.0, k)))) < 0.01
    straight = Mpc(CFG).solve(ReferenceLine.from_state(0.0, 0.0), rho_prev=k)
    x, y, _ = rollout(straight.rho, CFG.ds_m)
    # after 4 m the straight plan is outside the bend by half a metre: the row turned away
    miss = cross_track(x, y, ReferenceLine.from_state(0.0, 0.0, k))
    assert miss[-1] < -0.5


@pytest.mark.parametrize(
    ("heading_deg", "left_m", "radius_m"), [(5.0, 0.1, 9.0), (-10.0, -0.05, -12.0)]
)
def test_curved_mpc_reaches_the_exact_optimum_and_backends_agree(
    heading_deg: float, left_m: float, radius_m: float
) -> None:
    line = ReferenceLine.from_state(math.radians(heading_deg), left_m, 1.0 / radius_m)
    a = Mpc(CFG).solve(line, 0.0)
    b = Mpc(CFG, backend="osqp").solve(line, 0.0)
    c = Mpc(CFG, backend="cvxpy").solve(line, 0.0)
    assert a.status == "optimal" and a.converged
    np.testing.assert_allclose(a.rho, b.rho, atol=1e-6)
    np.testing.assert_allclose(a.rho, c.rho, atol=5e-4)
    _, best = exact_optimum(line, 0.0, CFG, [a.rho, np.zeros(CFG.horizon)])
    assert a.cost <= best * 1.01 + 1e-9
