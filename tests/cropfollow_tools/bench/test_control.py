"""`cropfollow bench control`: the MPC's step time and its cost gap to the exact optimum."""

from __future__ import annotations

from cropfollow_tools.bench.control import TARGET_GAP, bench_control


def test_bench_control_returns_timing_and_gap() -> None:
    r = bench_control(steps=40, gap_states=4)
    assert r.backend == "dense" and r.steps == 40 and r.gap_states == 4
    assert 0.0 < r.p50_ms <= r.p99_ms <= r.max_ms
    # a relative cost gap: the reference optimum is exact, so only float rounding (~1e-16)
    # takes it below zero
    assert -1e-12 <= r.gap_median <= r.gap_max < TARGET_GAP
    assert 1.0 <= r.iterations_mean <= 4.0  # MAX_ITERATIONS linearisations at most
    lines = r.lines()
    assert f"p99 {r.p99_ms:.2f} ms" in lines[1] and f"max {r.gap_max * 100:.4f}%" in lines[2]
