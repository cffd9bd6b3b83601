"""The shadow check: bad candidates fail with the right reason, a much better one passes, and
nothing is decided before the window is full.

The frames are synthetic: the truth weaves (φ std ~1.3°, d std ~0.025, as under a robot
steering itself in `cropfollow bench shadow`), the active model is the truth plus errors of
sim-0.2's size plus an "image content" error that every model shares (what makes two
models correlate, measured r ≈ +0.3), and candidates are made from the same truth.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from robot_agent.records import PerceptionResult
from robot_agent.shadow import (
    MAX_MEDIAN_HEADING_DIFF_DEG,
    MAX_P95_LATENCY_MS,
    MIN_CORRELATION,
    ShadowJudge,
    ShadowThresholds,
)

N = 900  # the default window's frames
METRES_PER_FRAME = 0.04  # 0.6 m/s at 15 FPS


def world(seed: int = 0, n: int = N) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 15.0
    heading = 1.8 * np.sin(2 * math.pi * t / 6.0)  # std ≈ 1.3°
    ratio = 0.5 + 0.035 * np.sin(2 * math.pi * t / 9.0 + 1.0)
    shared_h = rng.normal(0, 1.5, n)  # what the image shows that the label does not
    shared_d = rng.normal(0, 0.015, n)
    return {"h": heading, "d": ratio, "sh": shared_h, "sd": shared_d, "rng": rng}  # type: ignore[dict-item]


def results(
    h: np.ndarray, d: np.ndarray, version: str, sigma: tuple[float, float] = (2.3, 0.038)
) -> list[PerceptionResult]:
    return [
        PerceptionResult(float(a), float(b), sigma[0], sigma[1], k / 15.0, version)
        for k, (a, b) in enumerate(zip(h, d, strict=True))
    ]


def active_of(w: dict) -> list[PerceptionResult]:
    rng = w["rng"]
    n = len(w["h"])
    h = w["h"] + w["sh"] + rng.normal(0, 1.6, n)  # median |error| ≈ 1.5° as sim-0.2's
    d = w["d"] + w["sd"] + rng.normal(0, 0.03, n)
    return results(h, d, "active")


def feed(
    judge: ShadowJudge,
    active: list[PerceptionResult],
    candidate: list[PerceptionResult],
    latency_ms: float | list[float] = 10.0,
    active_latency_ms: float | None = 10.0,
    metres_per_frame: float = METRES_PER_FRAME,
) -> ShadowJudge:
    lat = latency_ms if isinstance(latency_ms, list) else [latency_ms] * len(candidate)
    for k, (a, c) in enumerate(zip(active, candidate, strict=True)):
        # the EKF's prediction: the active model smoothed (it is made of its outputs)
        prev = active[max(0, k - 1)]
        judge.observe(
            a,
            c,
            0.5 * (a.heading_deg + prev.heading_deg) if k else None,
            0.5 * (a.distance_ratio + prev.distance_ratio) if k else None,
            lat[k],
            k * metres_per_frame,
            active_latency_ms=active_latency_ms,
        )
    return judge


def test_sim_like_candidate_with_its_own_errors_passes() -> None:
    w = world(1)
    active = active_of(w)
    rng = np.random.default_rng(7)
    cand = results(
        w["h"] + w["sh"] + rng.normal(0, 2.6, N),  # sim-0.1-sized errors
        w["d"] + w["sd"] + rng.normal(0, 0.04, N),
        "sim-0.1",
        sigma=(5.9, 0.08),  # sim-0.1's wide σ
    )
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "pass", v.reason
    assert "candidate sim-0.1 passed shadow over 900 frames" in v.reason


def test_much_better_candidate_passes_though_it_disagrees() -> None:
    """Nearly the truth: it disagrees with the active model by the active model's own error
    (the measured sim-0.1 ↔ sim-0.2 amount), shares none of its image-content error."""
    w = world(2)
    rng = np.random.default_rng(3)
    # the active model as poor as sim-0.1 (its errors std ≈ 3.5°, 0.05)
    active = results(
        w["h"] + w["sh"] + rng.normal(0, 3.2, N), w["d"] + w["sd"] + rng.normal(0, 0.045, N), "old"
    )
    cand_h = w["h"] + rng.normal(0, 0.3, N)
    cand = results(cand_h, w["d"] + rng.normal(0, 0.005, N), "better", sigma=(0.8, 0.01))
    disagreement = np.median(
        [abs(a.heading_deg - c.heading_deg) for a, c in zip(active, cand, strict=True)]
    )
    assert 2.2 < disagreement < MAX_MEDIAN_HEADING_DIFF_DEG  # the measured 2.5°, not less
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "pass", v.reason


def test_mirrored_candidate_fails_on_its_sign() -> None:
    w = world(3)
    active = active_of(w)
    rng = np.random.default_rng(4)
    good_h = w["h"] + w["sh"] + rng.normal(0, 1.6, N)
    cand = results(-good_h, w["d"] + w["sd"] + rng.normal(0, 0.03, N), "mirrored")
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "fail"
    assert "heading φ correlates with the active model active at r = -" in v.reason
    assert "(mirrored?)" in v.reason and f"need ≥ {MIN_CORRELATION}" in v.reason
    # the same outputs unmirrored pass: the sign alone decided
    unmirrored = [replace(c, heading_deg=-c.heading_deg) for c in cand]
    assert feed(ShadowJudge(), active, unmirrored).verdict().state == "pass"


def test_constant_candidate_fails_as_constant() -> None:
    w = world(4)
    active = active_of(w)
    cand = results(np.zeros(N), np.full(N, 0.5), "constant")
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "fail"
    assert "its heading φ does not move: std 0°" in v.reason and "a constant output" in v.reason


def test_nan_candidate_fails_at_once_even_before_the_window_is_full() -> None:
    w = world(5, n=10)
    active = active_of(w)
    cand = results(w["h"], w["d"], "nan")
    cand[3] = replace(cand[3], distance_ratio=math.nan)
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "fail"
    assert "candidate nan gave a non-finite output at frame 4" in v.reason


def test_infinite_sigma_and_zero_sigma_fail() -> None:
    w = world(6, n=5)
    active = active_of(w)
    for bad, words in ((math.inf, "non-finite"), (0.0, "σ ≤ 0")):
        cand = results(w["h"], w["d"], "bad-sigma")
        cand[2] = replace(cand[2], sigma_heading_deg=bad)
        v = feed(ShadowJudge(), active, cand).verdict()
        assert v.state == "fail" and words in v.reason, v.reason


def test_ten_times_slow_candidate_fails_on_latency() -> None:
    w = world(7)
    active = active_of(w)
    cand = results(w["h"] + w["sh"], w["d"] + w["sd"], "slow")
    v = feed(ShadowJudge(), active, cand, latency_ms=100.0, active_latency_ms=10.0).verdict()
    assert v.state == "fail"
    assert "inference takes 10.0× the active model's time on the same frames" in v.reason
    assert "p95 100.0 ms against 10.0 ms" in v.reason
    # without the active model's times the absolute budget decides
    v = feed(ShadowJudge(), active, cand, latency_ms=100.0, active_latency_ms=None).verdict()
    assert v.state == "fail"
    assert f"exceeds the perception budget {MAX_P95_LATENCY_MS:.0f} ms" in v.reason


def test_a_preempted_frame_does_not_make_the_same_network_slow_but_3x_is() -> None:
    w = world(7)
    active = active_of(w)
    cand = results(w["h"] + w["sh"], w["d"] + w["sd"], "same")
    # every tenth frame the scheduler takes the core from the candidate's inference: its
    # p95 is 7x the active model's, as a loaded box gave a 6-frame judge, yet it is as fast
    lat = [3.5 if k % 10 == 0 else 0.5 for k in range(len(cand))]
    v = feed(ShadowJudge(), active, cand, latency_ms=lat, active_latency_ms=0.5).verdict()
    assert v.state == "pass", v.reason
    v = feed(ShadowJudge(), active, cand, latency_ms=1.5, active_latency_ms=0.5).verdict()
    assert v.state == "fail" and "3.0× the active model's time" in v.reason, v.reason


def test_a_busy_cpu_slowing_both_models_is_not_the_candidate_s_fault() -> None:
    w = world(8)
    active = active_of(w)
    cand = results(w["h"] + w["sh"], w["d"] + w["sd"], "same-speed")
    v = feed(ShadowJudge(), active, cand, latency_ms=45.0, active_latency_ms=40.0).verdict()
    assert v.state == "pass", v.reason  # both over the 30 ms budget: the ratio 1.1 decides


def test_candidate_that_disagrees_beyond_the_threshold_fails() -> None:
    w = world(9)
    active = active_of(w)
    cand = results(w["h"] + w["sh"] + 8.0, w["d"] + w["sd"], "biased")  # 8° off
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "fail"
    assert "disagrees with the active model active: |Δφ| median" in v.reason
    assert f"exceeds {MAX_MEDIAN_HEADING_DIFF_DEG:.3g}°" in v.reason


def test_out_of_range_ratio_and_unsure_sigma_fail() -> None:
    w = world(10)
    active = active_of(w)
    cand = results(w["h"] + w["sh"], w["d"] + w["sd"], "wide")
    for k in range(0, N, 20):  # 5% of frames at d = 1.5: beyond safety's −0.2–1.2
        cand[k] = replace(cand[k], distance_ratio=1.5)
    v = feed(ShadowJudge(), active, cand).verdict()
    assert v.state == "fail" and "5.0% of outputs beyond ±60° or d -0.2–1.2" in v.reason
    unsure = results(w["h"] + w["sh"], w["d"] + w["sd"], "unsure", sigma=(12.0, 0.04))
    v = feed(ShadowJudge(), active, unsure).verdict()
    assert v.state == "fail" and "σ_φ median 12° exceeds 8°" in v.reason
    cocky = results(w["h"] + w["sh"], w["d"] + w["sd"], "cocky", sigma=(0.05, 0.04))
    v = feed(ShadowJudge(), active, cocky).verdict()
    assert v.state == "fail" and "over-confident" in v.reason


@pytest.mark.parametrize(("frames", "metres_per_frame"), [(N - 1, 1.0), (N, 0.02)])
def test_not_enough_frames_or_metres_is_pending(frames: int, metres_per_frame: float) -> None:
    w = world(11, n=frames)
    active = active_of(w)
    cand = results(w["h"] + w["sh"], w["d"] + w["sd"], "good")
    v = feed(ShadowJudge(), active, cand, metres_per_frame=metres_per_frame).verdict()
    assert v.state == "pending", v.reason
    assert v.reason.startswith(f"shadow: {frames} of 900 frames")
    # a much shorter window, reached: the same frames are judged
    short = ShadowJudge(ShadowThresholds(min_frames=frames, min_distance_m=1.0))
    assert feed(short, active, cand, metres_per_frame=metres_per_frame).verdict().state == "pass"


def test_odometer_that_restarts_at_a_new_row_still_counts() -> None:
    j = ShadowJudge(ShadowThresholds(min_frames=2, min_distance_m=3.0))
    r = PerceptionResult(1.0, 0.5, 2.0, 0.04, 0.0, "m")
    for odo in (0.0, 2.0, 0.0, 1.5):  # 2 m, a new row, 1.5 m
        j.observe(r, r, None, None, 5.0, odo)
    assert j.distance_m == pytest.approx(3.5)


def test_bad_arguments_say_what_was_wrong() -> None:
    with pytest.raises(ValueError, match="min_frames must be at least 2"):
        ShadowThresholds(min_frames=1)
    r = PerceptionResult(1.0, 0.5, 2.0, 0.04, 0.0, "m")
    with pytest.raises(ValueError, match="candidate_latency_ms must be a finite time"):
        ShadowJudge().observe(r, r, None, None, math.nan, 0.0)
    with pytest.raises(ValueError, match="distance_m must be a finite odometer reading"):
        ShadowJudge().observe(r, r, None, None, 5.0, math.inf)


def test_a_decided_verdict_is_final() -> None:
    w = world(12)
    active = active_of(w)
    good = results(w["h"] + w["sh"], w["d"] + w["sd"], "good")
    j = feed(ShadowJudge(), active, good)
    v = j.verdict()
    assert v.state == "pass"
    feed(j, active, results(np.zeros(N), np.full(N, 0.5), "good"))  # constants after the pass
    assert j.verdict() == v and j.frames == 2 * N
