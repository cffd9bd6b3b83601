"""The dense box-constrained QP solver against KKT conditions and an independent solver."""

from __future__ import annotations

import numpy as np
import pytest

from robot_agent.box_qp import BoxQp, solve_box_qp


def _problem(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    a = rng.normal(size=(n, n))
    return a @ a.T + 0.1 * np.eye(n), rng.normal(0.0, 5.0, n)


def _kkt_violation(p, q, lo, hi, x) -> float:  # type: ignore[no-untyped-def]
    g = p @ x + q
    free = (x > lo) & (x < hi)
    worst = float(np.max(np.abs(g[free]), initial=0.0))  # stationary where free
    worst = max(worst, float(np.max(-g[x <= lo], initial=0.0)))  # pushes outwards at lower
    return max(worst, float(np.max(g[x >= hi], initial=0.0)))


@pytest.mark.parametrize("seed", range(20))
def test_random_problems_meet_kkt_and_match_scipy(seed: int) -> None:
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    n = 20
    p, q = _problem(rng, n)
    lo, hi = np.full(n, -0.5), np.full(n, 0.5)
    result = solve_box_qp(p, q, lo, hi, rng.uniform(-1, 1, n))
    assert result.solved
    assert np.all(result.x >= lo) and np.all(result.x <= hi)
    assert _kkt_violation(p, q, lo, hi, result.x) < 1e-9
    ref = minimize(
        lambda x: 0.5 * x @ p @ x + q @ x,
        np.zeros(n),
        jac=lambda x: p @ x + q,
        method="L-BFGS-B",
        bounds=list(zip(lo, hi, strict=True)),
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10_000},
    )
    np.testing.assert_allclose(result.x, ref.x, atol=1e-5)
    assert 0.5 * result.x @ p @ result.x + q @ result.x <= ref.fun + 1e-10


def test_interior_optimum_is_one_solve_and_exact() -> None:
    rng = np.random.default_rng(1)
    p, q = _problem(rng, 8)
    x = np.linalg.solve(p, -q)
    box = BoxQp(np.full(8, -np.inf), np.full(8, np.inf))
    result = box.solve(p, q)
    assert result.iterations == 1 and result.active == 0
    np.testing.assert_allclose(result.x, x, rtol=1e-12)


def test_warm_start_at_the_active_set_needs_few_iterations() -> None:
    rng = np.random.default_rng(2)
    p, q = _problem(rng, 20)
    box = BoxQp(np.full(20, -0.2), np.full(20, 0.2))
    cold = box.solve(p, q)
    warm = box.solve(p, q, cold.x)
    assert cold.active > 0 and warm.active == cold.active
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-12)
    assert warm.iterations <= 3 < cold.iterations


def test_pinned_variable_stays_at_its_value() -> None:
    p, q = np.eye(3), np.array([1.0, -1.0, 0.5])
    result = solve_box_qp(p, q, np.array([-1.0, 0.3, -1.0]), np.array([1.0, 0.3, 1.0]))
    np.testing.assert_allclose(result.x, [-1.0, 0.3, -0.5])


def test_bad_input_is_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="lower ≤ upper"):
        BoxQp(np.array([1.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="one length"):
        BoxQp(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match=r"P \(2, 2\)"):
        BoxQp(np.zeros(2), np.ones(2)).solve(np.eye(3), np.zeros(3))


def test_a_singular_hessian_is_reported_unsolved() -> None:
    box = BoxQp(np.full(2, -1.0), np.full(2, 1.0))
    with np.errstate(invalid="ignore"):
        result = box.solve(np.zeros((2, 2)), np.ones(2))
    assert not result.solved
