"""The row's curvature from successive headings to the row and the robot's own turning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.row_curvature import MAX_CURVATURE_PER_M, RowCurvature


def _drive(kappa: float, sigma_deg: float, metres: float, seed: int = 0, weave: float = 0.1):
    """A robot that weaves (its yaw wanders) along a row of curvature κ, measuring φ with
    noise and a constant bias every 3 cm."""
    rng = np.random.default_rng(seed)
    est = RowCurvature()
    ds, yaw, s = 0.03, 0.0, 0.0
    bias = math.radians(1.5)  # a network's steady bias cancels in the slope
    while s < metres:
        dyaw = kappa * ds + weave * math.sin(s) * ds  # follows the row, plus a weave
        est.move(ds, dyaw)
        yaw += dyaw
        s += ds
        row = kappa * s
        phi = yaw - row + bias + math.radians(sigma_deg) * rng.standard_normal()
        est.observe(phi, math.radians(sigma_deg))
    return est


@pytest.mark.parametrize("radius_m", [9.0, -9.0, 30.0])
def test_a_curved_rows_curvature_is_found_through_noise_and_bias(radius_m: float) -> None:
    est = _drive(1.0 / radius_m, sigma_deg=2.0, metres=6.0)
    k, se = est.estimate()
    assert k == pytest.approx(1.0 / radius_m, abs=3 * se) and se < 0.01
    assert est.curvature_per_m == pytest.approx(1.0 / radius_m, rel=0.1)


def test_a_straight_row_stays_straight() -> None:
    for seed in range(5):
        est = _drive(0.0, sigma_deg=3.0, metres=6.0, seed=seed)
        assert abs(est.curvature_per_m) < 0.01  # a radius over 100 m: noise is not a bend


def test_too_little_row_gives_no_estimate_and_a_reset_forgets() -> None:
    est = _drive(0.1, sigma_deg=1.0, metres=0.5)
    assert est.estimate() == (0.0, math.inf) and est.curvature_per_m == 0.0
    est = _drive(0.1, sigma_deg=1.0, metres=5.0)
    assert est.curvature_per_m > 0.08
    est.reset()
    assert est.curvature_per_m == 0.0


def test_the_estimate_is_held_to_what_the_controller_can_drive() -> None:
    est = _drive(3.0, sigma_deg=0.5, metres=2.0, weave=0.0)
    assert est.curvature_per_m == MAX_CURVATURE_PER_M
    with pytest.raises(ValueError, match="motion must be finite"):
        est.move(float("nan"), 0.0)


def test_the_running_fit_equals_a_fresh_fit_of_the_window_after_a_long_drive() -> None:
    """The fit keeps running sums; after 200 m of a bending, weaving row (the anchor left
    the window dozens of times) it must equal a weighted least-squares fit of the window's
    samples done from scratch."""
    rng = np.random.default_rng(3)
    est = RowCurvature()
    yaw, s = 0.0, 0.0
    while s < 200.0:
        ds = 0.02 + 0.02 * rng.random()
        dyaw = 0.05 * math.sin(s / 7.0) * ds
        est.move(ds, dyaw)
        yaw, s = yaw + dyaw, s + ds
        est.observe(0.02 * rng.standard_normal(), math.radians(1.0 + 3.0 * rng.random()))
    window = np.array(est._samples)
    assert window[0, 0] >= s - est.window_m and len(window) > 50
    x, y, w = window.T
    mx, my = np.average(x, weights=w), np.average(y, weights=w)
    sxx = float(np.sum(w * (x - mx) ** 2))
    k, se = est.estimate()
    assert k == pytest.approx(float(np.sum(w * (x - mx) * (y - my))) / sxx, rel=1e-9, abs=1e-12)
    assert se == pytest.approx(math.sqrt(1.0 / sxx), rel=1e-9)


def test_the_running_sums_are_rebuilt_about_once_a_window() -> None:
    est = RowCurvature()
    rebuilds = 0
    rebuild = est._rebuild

    def counted() -> None:
        nonlocal rebuilds
        rebuilds += 1
        rebuild()

    est._rebuild = counted  # type: ignore[method-assign]
    for _ in range(2000):  # 60 m at 3 cm a result: 20 windows of 3 m
        est.move(0.03, 0.0)
        est.observe(0.0)
    assert 15 <= rebuilds <= 25
