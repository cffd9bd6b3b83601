"""Poisson intervals against scipy's chi-square form, and metres per intervention."""

from __future__ import annotations

import math

import pytest

from cropfollow.stats import more_often_p, per_intervention, poisson_cdf, poisson_interval


@pytest.mark.parametrize("k", [0, 1, 2, 5, 17, 100, 1000])
def test_garwood_matches_the_chi_square_form(k: int) -> None:
    chi2 = pytest.importorskip("scipy.stats").chi2
    lo, hi = poisson_interval(k)
    assert lo == pytest.approx(0.0 if k == 0 else chi2.ppf(0.025, 2 * k) / 2, rel=1e-9, abs=1e-12)
    assert hi == pytest.approx(chi2.ppf(0.975, 2 * k + 2) / 2, rel=1e-9)


def test_cdf_and_known_values() -> None:
    assert poisson_cdf(0, 2.0) == pytest.approx(math.exp(-2.0))
    assert poisson_interval(0)[1] == pytest.approx(3.6889, abs=1e-4)  # the textbook 3.69
    with pytest.raises(ValueError, match="negative"):
        poisson_interval(-1)


def test_metres_per_intervention() -> None:
    # zero interventions: the same exact two-sided interval as any other count, so
    # 10,000 m clean is "≥ 2,711 m" from the server and the simulator alike
    none = per_intervention(10_000.0, 0)
    assert none.per_intervention_m is None and none.high_m is None
    assert none.low_m == pytest.approx(10_000.0 / poisson_interval(0)[1])
    assert round(none.low_m) == 2711
    assert none.method == "Garwood exact Poisson"
    assert none.point_or_inf_m() == math.inf
    assert none.interval_or_inf_m() == (pytest.approx(2710.8, abs=0.1), math.inf)
    some = per_intervention(1000.0, 4)
    lo, hi = poisson_interval(4)
    assert some.per_intervention_m == 250.0
    assert (some.low_m, some.high_m) == pytest.approx((1000.0 / hi, 1000.0 / lo))
    assert some.low_m < 250.0 < some.high_m
    assert some.interval_or_inf_m() == pytest.approx((1000.0 / hi, 1000.0 / lo))
    assert per_intervention(0.0, 0).low_m is None
    with pytest.raises(ValueError, match="negative"):
        per_intervention(-1.0, 0)


@pytest.mark.parametrize(
    ("a", "da", "b", "db"), [(9, 1200.0, 1, 1200.0), (5, 240.0, 2, 240.0), (3, 100.0, 7, 300.0)]
)
def test_more_often_is_the_binomial_tail_given_the_total(a, da, b, db) -> None:
    binom = pytest.importorskip("scipy.stats").binom
    p = more_often_p(a, da, b, db)
    assert p == pytest.approx(binom.sf(a - 1, a + b, da / (da + db)), rel=1e-9)


def test_more_often_known_cases_and_bad_input() -> None:
    # 9 against 1 in equal metres: P(X ≥ 9 | n 10, ½) = 11 / 1024
    assert more_often_p(9, 1200.0, 1, 1200.0) == pytest.approx(11 / 1024)
    assert more_often_p(1, 1200.0, 9, 1200.0) == pytest.approx(1 - 1 / 1024)
    assert more_often_p(0, 100.0, 0, 100.0) == 1.0  # nothing either way: no evidence
    assert more_often_p(4, 100.0, 0, 100.0) == pytest.approx(1 / 16)
    # the same counts in twice the metres for A are weaker evidence that A comes more often
    assert more_often_p(4, 200.0, 2, 100.0) > more_often_p(4, 100.0, 2, 100.0)
    with pytest.raises(ValueError, match="negative"):
        more_often_p(-1, 100.0, 0, 100.0)
    with pytest.raises(ValueError, match="positive"):
        more_often_p(1, 0.0, 0, 100.0)
