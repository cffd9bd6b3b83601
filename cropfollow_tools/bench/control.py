"""`cropfollow bench control`: MPC step time and optimality on this machine — p50/p99 of one
step along a drive-like sequence of states, and the gap of its cost to the exact nonlinear
optimum (scipy SLSQP)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_agent.controller import Mpc, MpcConfig, ReferenceLine
from robot_agent.controller_reference import exact_optimum

TARGET_P99_MS = 5.0  # DESIGN.md: MPC step (N=20) ≤ 5 ms p99
TARGET_GAP = 0.01  # DESIGN.md: cost within 1% of the exact nonlinear optimum


def drive_like_states(steps: int, seed: int) -> list[tuple[float, float]]:
    """(heading_rad, left_offset_m) drifting like a robot's filtered state at 20 Hz, with
    occasional jumps (a gap, a re-initialised filter)."""
    rng = np.random.default_rng(seed)
    phi, e, out = 0.0, 0.0, []
    for _ in range(steps):
        phi = 0.97 * phi + rng.normal(0.0, math.radians(0.8))
        e = 0.98 * e + rng.normal(0.0, 0.004)
        if rng.uniform() < 0.01:
            phi, e = math.radians(rng.uniform(-25, 25)), rng.uniform(-0.2, 0.2)
        out.append((phi, e))
    return out


@dataclass(frozen=True)
class ControlBench:
    backend: str
    horizon: int
    ds_m: float
    steps: int
    gap_states: int  # steps also solved exactly
    p50_ms: float
    p99_ms: float
    max_ms: float
    gap_median: float  # (cost − exact optimum) / exact optimum
    gap_max: float
    iterations_mean: float  # linearisations per step

    @property
    def meets_targets(self) -> bool:
        return self.p99_ms <= TARGET_P99_MS and self.gap_max <= TARGET_GAP

    def lines(self) -> list[str]:
        return [
            f"bench control: MPC N={self.horizon}, Δs={self.ds_m} m, backend {self.backend}, "
            f"{self.steps} steps of a drive-like state sequence; gap on {self.gap_states} of "
            "them against scipy SLSQP",
            f"step: p50 {self.p50_ms:.2f} ms, p99 {self.p99_ms:.2f} ms, max "
            f"{self.max_ms:.2f} ms; {self.iterations_mean:.2f} linearisations per step",
            f"cost gap to the exact optimum: median {self.gap_median * 100:.4f}%, max "
            f"{self.gap_max * 100:.4f}%",
            f"target p99 ≤ {TARGET_P99_MS:.0f} ms: {'met' if self.p99_ms <= TARGET_P99_MS else 'MISSED'}; "
            f"gap ≤ {TARGET_GAP * 100:.0f}%: {'met' if self.gap_max <= TARGET_GAP else 'MISSED'}",
        ]


def bench_control(
    steps: int = 1000, gap_states: int = 100, seed: int = 0, backend: str = "dense"
) -> ControlBench:
    cfg = MpcConfig()
    mpc = Mpc(cfg, backend=backend)
    times, iters, gaps = [], [], []
    rho_prev = 0.0
    states = drive_like_states(steps, seed)
    mpc.solve(ReferenceLine.from_state(0.0, 0.0))  # warm-up outside the timing
    for k, (phi, e) in enumerate(states):
        line = ReferenceLine.from_state(phi, e)
        result = mpc.solve(line, rho_prev)
        times.append(result.solve_ms)
        iters.append(result.iterations)
        if k % max(1, steps // gap_states) == 0:
            _, best = exact_optimum(line, rho_prev, cfg, [result.rho, np.zeros(cfg.horizon)])
            gaps.append((result.cost - best) / max(best, 1e-12))
        rho_prev = result.rho_now
    t, g = np.asarray(times), np.asarray(gaps)
    return ControlBench(
        backend=backend,
        horizon=cfg.horizon,
        ds_m=cfg.ds_m,
        steps=steps,
        gap_states=len(g),
        p50_ms=float(np.median(t)),
        p99_ms=float(np.percentile(t, 99)),
        max_ms=float(t.max()),
        gap_median=float(np.median(g)),
        gap_max=float(g.max()),
        iterations_mean=float(np.mean(iters)),
    )
