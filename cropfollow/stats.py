"""Exact (Garwood) confidence intervals on a Poisson count, and metres per intervention.

Pure standard library, so the server, the simulator's evaluation and the notes all quote the
same figures. The interval on the mean μ of a Poisson count k at confidence 1 − α is

    lower: P(X ≥ k | μ) = α/2   (0 when k = 0)
    upper: P(X ≤ k | μ) = α/2

solved here by bisection on the Poisson CDF (the chi-square form χ²(α/2, 2k)/2 is the same).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CONFIDENCE = 0.95  # the interval every report quotes (DESIGN.md, "The fleet server")


def poisson_cdf(k: int, mu: float) -> float:
    """P(X ≤ k) for X ~ Poisson(mu), summed in log space so large k and mu do not overflow."""
    if mu <= 0.0:
        return 1.0
    log_terms = [i * math.log(mu) - mu - math.lgamma(i + 1) for i in range(k + 1)]
    top = max(log_terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in log_terms))


def _solve(f, target: float, lo: float, hi: float) -> float:  # type: ignore[no-untyped-def]
    """The μ in [lo, hi] where the decreasing function f(μ) equals target."""
    while f(hi) > target:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if f(mid) > target:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def poisson_interval(count: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact (Garwood) interval on a Poisson mean given ``count`` events."""
    if count < 0:
        raise ValueError(f"a count cannot be negative, got {count}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    a = (1.0 - confidence) / 2.0
    upper = _solve(lambda mu: poisson_cdf(count, mu), a, 0.0, count + 10.0)
    if count == 0:
        return 0.0, upper
    # P(X ≥ k | μ) = 1 − P(X ≤ k − 1 | μ) rises with μ; solve 1 − that, which falls.
    lower = _solve(lambda mu: poisson_cdf(count - 1, mu), 1.0 - a, 0.0, float(count))
    return lower, upper


@dataclass(frozen=True)
class PerIntervention:
    """Metres per intervention with its count, distance and 95% interval.

    ``low_m`` / ``high_m`` bound the distance between interventions: distance over the upper
    and lower ends of the exact (Garwood) Poisson interval on the count. The same two-sided
    interval holds at zero: the point value and the upper bound are unbounded (None) and the
    lower bound is distance / 3.689 (the interval's upper end for a count of 0). One convention
    everywhere: the server's metrics, the simulator's runs and its evaluation tables.
    """

    distance_m: float
    interventions: int
    per_intervention_m: float | None
    low_m: float | None
    high_m: float | None
    method: str = "Garwood exact Poisson"

    def as_dict(self) -> dict[str, float | int | str | None]:
        return {
            "distance_m": self.distance_m,
            "interventions": self.interventions,
            "m_per_intervention": self.per_intervention_m,
            "ci95_low_m": self.low_m,
            "ci95_high_m": self.high_m,
            "interval": self.method,
        }

    def point_or_inf_m(self) -> float:
        """The point value, infinite where there were no interventions (the simulator's
        reports print it as ∞)."""
        return math.inf if self.per_intervention_m is None else self.per_intervention_m

    def interval_or_inf_m(self) -> tuple[float, float]:
        """(low, high) with an unbounded end as infinity and no distance as 0."""
        low = 0.0 if self.low_m is None else self.low_m
        return low, math.inf if self.high_m is None else self.high_m


def per_intervention(distance_m: float, interventions: int) -> PerIntervention:
    """Distance per intervention with the exact 95% Poisson interval on the count."""
    if distance_m < 0:
        raise ValueError(f"distance cannot be negative, got {distance_m} m")
    lo, hi = poisson_interval(interventions)
    if interventions == 0:
        return PerIntervention(
            distance_m, 0, None, distance_m / hi if distance_m > 0 else None, None
        )
    return PerIntervention(
        distance_m, interventions, distance_m / interventions, distance_m / hi, distance_m / lo
    )


def more_often_p(count_a: int, distance_a_m: float, count_b: int, distance_b_m: float) -> float:
    """One-sided exact p-value that A's interventions come more often per metre than B's.

    Conditional on the total n = a + b, A's count is binomial with p = d_A / (d_A + d_B)
    when the two rates are equal, so the p-value is P(X ≥ a) for X ~ Binomial(n, p) (the
    conditional test for two Poisson rates; exact, no large-count approximation). 1.0 when
    neither had one: no evidence either way. Used for orderings such as "fewer
    interventions at a higher frame rate", which two overlapping intervals cannot decide."""
    if count_a < 0 or count_b < 0:
        raise ValueError(f"counts cannot be negative, got {count_a} and {count_b}")
    if not (distance_a_m > 0 and distance_b_m > 0):
        raise ValueError(
            f"both distances must be positive, got {distance_a_m} m and {distance_b_m} m"
        )
    n = count_a + count_b
    p = distance_a_m / (distance_a_m + distance_b_m)
    # the upper tail, term by term in log space (n is at most a few hundred here)
    tail = 0.0
    for k in range(count_a, n + 1):
        tail += math.exp(
            math.lgamma(n + 1)
            - math.lgamma(k + 1)
            - math.lgamma(n - k + 1)
            + (k * math.log(p) if k else 0.0)
            + ((n - k) * math.log1p(-p) if n - k else 0.0)
        )
    return min(1.0, tail)
