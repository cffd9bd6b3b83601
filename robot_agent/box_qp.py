"""An exact solver for small dense box-constrained QPs: min ½xᵀPx + qᵀx, lo ≤ x ≤ hi, P ≻ 0.

The MPC's QP has 20 variables and only bounds; a general solver's interface (OSQP's: setup
data, update, settings checks) costs more than the solve. This is the primal active-set
method (Nocedal & Wright, *Numerical Optimization*, 2nd ed., Algorithm 16.3) specialised to
bounds: a working set W of variables held at a bound; each iteration solves the equality-
constrained problem over the free variables (one dense solve of P_FF), steps towards its
minimiser until a bound blocks (which joins W), and at the minimiser on W releases the bound
whose multiplier has the wrong sign. With P strictly convex it ends at the exact optimum
(the KKT conditions hold to rounding) in finitely many iterations; when the unconstrained
minimiser is inside the box — nearly every control step — that is one solve, tried first.

A warm start (the previous plan) seeds W with the variables it has at a bound, so a plan
that saturates the curvature limit is found again in about one iteration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

try:  # LAPACK's gesv as numpy's gufunc, without np.linalg.solve's wrapper (half its cost here)
    from numpy.linalg._umath_linalg import solve1 as _gesv
except ImportError:  # another numpy's layout: the public function, same LAPACK routine
    _gesv = None

MAX_ITERATIONS_PER_VARIABLE = 10  # far above what a strictly convex problem needs (≤ 2n typ.)
KKT_TOLERANCE = 1e-12  # a multiplier this negative (relative to the gradient's scale) is noise


def _solve(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """a⁻¹b; NaN for a singular a (numpy warns; the callers report it unsolved) where
    np.linalg.solve would raise — an errstate to silence it would cost as much again."""
    if _gesv is None:
        try:
            return np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            return np.full(len(b), np.nan)
    return _gesv(a, b, signature="dd->d")  # type: ignore[no-any-return]


@dataclass(frozen=True)
class BoxQpResult:
    x: NDArray[np.float64]
    iterations: int
    solved: bool
    active: int  # variables at a bound at the solution


@dataclass(frozen=True)
class BoxQp:
    """Bounds checked once; ``solve`` per problem (the MPC solves thousands with one box)."""

    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    # r when the box is |xᵢ| ≤ r for every i (the MPC's): one test instead of two
    radius: float | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        if self.lower.ndim != 1 or self.lower.shape != self.upper.shape:
            raise ValueError(
                f"box QP bounds must be two vectors of one length, got {self.lower.shape} "
                f"and {self.upper.shape}"
            )
        if not (self.lower <= self.upper).all():
            raise ValueError("box QP needs lower ≤ upper in every coordinate: swap the bounds")
        r = float(self.upper[0]) if len(self.upper) else 0.0
        if (self.upper == r).all() and (self.lower == -r).all():
            object.__setattr__(self, "radius", r)

    def solve(
        self,
        p: NDArray[np.float64],
        q: NDArray[np.float64],
        guess: NDArray[np.float64] | None = None,
    ) -> BoxQpResult:
        """The minimiser of ½xᵀPx + qᵀx in the box (P symmetric positive definite); ``guess``
        seeds the working set when the unconstrained minimiser leaves the box. A solved
        result is finite and in the box."""
        n = len(self.lower)
        if p.shape != (n, n) or q.shape != (n,):
            raise ValueError(f"box QP needs P ({n}, {n}) and q ({n},), got {p.shape}, {q.shape}")
        # The unconstrained minimiser, when it lies in the box, is the answer (P ≻ 0).
        x = _solve(p, -q)
        inside = (
            abs(x).max() <= self.radius
            if self.radius is not None
            else (x >= self.lower).all() and (x <= self.upper).all()
        )
        if inside:
            return BoxQpResult(x, 1, True, 0)
        if not np.isfinite(x).all():
            return BoxQpResult(x, 1, False, 0)  # P is singular: not a problem this solves
        result = _active_set(p, q, self.lower, self.upper, guess)
        if result.solved and not np.isfinite(result.x).all():
            return BoxQpResult(result.x, result.iterations, False, result.active)
        return result


def solve_box_qp(
    p: NDArray[np.float64],
    q: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    guess: NDArray[np.float64] | None = None,
) -> BoxQpResult:
    """The minimiser of ½xᵀPx + qᵀx over lower ≤ x ≤ upper (P symmetric positive definite)."""
    return BoxQp(np.asarray(lower, float), np.asarray(upper, float)).solve(p, q, guess)


def _active_set(
    p: NDArray[np.float64],
    q: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
    guess: NDArray[np.float64] | None,
) -> BoxQpResult:
    n = len(q)
    x = np.zeros(n) if guess is None else np.clip(guess, lower, upper)
    at_lower = x <= lower
    at_upper = x >= upper
    working = at_lower | at_upper
    x[at_lower] = lower[at_lower]
    x[at_upper] = upper[at_upper]
    pinned = lower == upper
    scale = 1.0 + float(np.max(np.abs(q)))
    for iteration in range(1, MAX_ITERATIONS_PER_VARIABLE * n + 1):
        free = ~working
        g = p @ x + q
        if free.any():
            idx = np.flatnonzero(free)
            step = np.zeros(n)
            step[idx] = -_solve(p[np.ix_(idx, idx)], g[idx])
            # the longest feasible fraction of the step, and the bound that stops it
            room = np.full(n, np.inf)
            down, up = free & (step < 0.0), free & (step > 0.0)
            room[down] = (lower[down] - x[down]) / step[down]
            room[up] = (upper[up] - x[up]) / step[up]
            block = int(np.argmin(room))
            if room[block] < 1.0:
                x += max(float(room[block]), 0.0) * step
                x[block] = lower[block] if step[block] < 0.0 else upper[block]
                working[block] = True
                continue
            x += step
            g = p @ x + q
        # x minimises over the free variables: check the multipliers of the held bounds
        multiplier = np.where(x <= lower, g, -g)
        multiplier[~working | pinned] = np.inf  # a pinned variable stays pinned
        worst = int(np.argmin(multiplier))
        if multiplier[worst] >= -KKT_TOLERANCE * scale:
            return BoxQpResult(x, iteration + 1, True, int(working.sum()))
        working[worst] = False
    return BoxQpResult(x, MAX_ITERATIONS_PER_VARIABLE * n + 1, False, int(working.sum()))
