"""`cropfollow bench shadow`: its arithmetic — differences, percentiles, the worst of both
directions, the implied thresholds and the made-bad candidates — on recorded frames made here
(the closed loop with real packages is what the command runs; docs/ota.md has its figures)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cropfollow_tools.bench.shadow import (
    FAULTS,
    SLOW_FACTOR,
    Direction,
    ShadowBench,
    ShadowFrame,
    direction_pairs,
    implied_threshold,
    judge,
)
from robot_agent.records import PerceptionResult
from robot_agent.shadow import ShadowThresholds


def _direction(steering: str, shadow: str, offset_deg: float, n: int = 200) -> Direction:
    rng = np.random.default_rng(0)
    truth = 2.0 * np.sin(np.arange(n) / 10.0)
    d = Direction(steering, shadow, distance_m=n * 0.04)
    ratio = 0.5 + 0.03 * np.sin(np.arange(n) / 7.0)
    for k in range(n):
        shared, shared_d = float(rng.normal(0, 1.0)), float(rng.normal(0, 0.01))
        h, r = truth[k] + shared, ratio[k] + shared_d
        a = PerceptionResult(h, r, 2.0, 0.04, k / 15, steering)
        c = PerceptionResult(h + offset_deg, r + 0.02, 2.5, 0.05, k / 15, shadow)
        d.frames.append(
            ShadowFrame(a, c, float(truth[k]), float(ratio[k]), h, r, 10.0, 11.0, k * 0.04)
        )
    return d


def test_pairs_measure_the_differences_exactly() -> None:
    d = _direction("a", "b", offset_deg=1.5)
    model, steer_truth, shadow_truth, shadow_pred, steer_pred = direction_pairs(d)
    assert model.heading_deg == pytest.approx((1.5, 1.5, 1.5))  # a constant offset: every pct
    assert model.ratio == pytest.approx((0.02, 0.02, 0.02))
    assert model.heading_r == pytest.approx(1.0)  # an offset does not change the correlation
    assert steer_pred.heading_deg == pytest.approx((0.0, 0.0, 0.0))  # the prediction is a's
    assert shadow_pred.heading_deg == pytest.approx((1.5, 1.5, 1.5))
    errors = [abs(f.active.heading_deg - f.truth_heading_deg) for f in d.frames]
    assert steer_truth.heading_deg[0] == pytest.approx(float(np.median(errors)))
    assert shadow_truth.heading_deg[1] > steer_truth.heading_deg[1]


def test_worst_of_both_directions_and_implied_thresholds() -> None:
    bench = ShadowBench([_direction("a", "b", 1.5), _direction("b", "a", -3.0)], ["x"], 200, 1.0)
    worst = bench.worst_model_pair()
    assert worst.heading_deg[0] == pytest.approx(3.0) and worst.ratio[0] == pytest.approx(0.02)
    assert implied_threshold(2.58) == 5.5  # 5.16 rounded up to the next 0.5
    assert implied_threshold(7.03) == 14.5
    assert implied_threshold(0.094, step=0.01) == pytest.approx(0.19)
    assert implied_threshold(2.5) == 5.0  # exactly on a step stays there
    with pytest.raises(ValueError, match="finite and ≥ 0"):
        implied_threshold(math.nan)
    lines = bench.lines()
    assert any(
        line.startswith("implied thresholds (× 2, rounded up): |Δφ| median 6.0°") for line in lines
    )


def test_made_bad_candidates_fail_and_the_real_one_passes() -> None:
    d = _direction("a", "b", offset_deg=0.5)
    th = ShadowThresholds(min_frames=200, min_distance_m=1.0)
    verdicts = {name: judge(d, fault, th).verdict() for name, fault in FAULTS.items()}
    assert verdicts["as is"].state == "pass", verdicts["as is"].reason
    assert verdicts["perfect (the truth)"].state == "pass"
    assert "(mirrored?)" in verdicts["mirrored φ"].reason
    assert "a constant output" in verdicts["constant"].reason
    assert "non-finite output at frame 1" in verdicts["NaN"].reason
    slow = verdicts[f"{SLOW_FACTOR:.0f}x slow"]
    assert slow.state == "fail", slow.reason
    assert "inference takes 11.0× the active model's time on the same frames" in slow.reason
    assert "p95 110.0 ms against 10.0 ms" in slow.reason
