"""The robot's own triggers: σ above safety's limits on half of a second's results (at most
once a minute), and a candidate model leaving the shadow slot with a failed verdict."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

from robot_agent.clips.triggers import (
    HIGH_SIGMA_COOLDOWN_S,
    HIGH_SIGMA_HEADING_DEG,
    HIGH_SIGMA_RATIO,
    HighSigmaWatch,
    ShadowFailWatch,
)
from robot_agent.records import PerceptionResult
from robot_agent.shadow import ShadowJudge, ShadowThresholds

FPS = 15.0


def _feed(watch: HighSigmaWatch, t0: float, seconds: float, unsure_every: int) -> list[float]:
    """Results at FPS, every ``unsure_every``-th unsure (σ_φ above the limit); the stamps at
    which the watch fired."""
    fired = []
    for n in range(round(seconds * FPS)):
        t = t0 + n / FPS
        sigma = HIGH_SIGMA_HEADING_DEG + 1.0 if n % unsure_every == 0 else 2.0
        if watch.observe(t, sigma, 0.03):
            fired.append(t)
    return fired


def test_a_model_unsure_on_half_its_results_fires_once_a_minute_at_most() -> None:
    watch = HighSigmaWatch()
    fired = _feed(watch, 0.0, 130.0, unsure_every=2)
    assert fired[0] < 0.5  # within its first second
    gaps = [b - a for a, b in itertools.pairwise(fired)]
    assert len(fired) == 3 and all(g >= HIGH_SIGMA_COOLDOWN_S for g in gaps)


def test_a_model_mostly_sure_never_fires() -> None:
    assert _feed(HighSigmaWatch(), 0.0, 60.0, unsure_every=3) == []  # a third unsure


def test_sigma_d_a_non_number_and_no_sigma_heads() -> None:
    watch = HighSigmaWatch()
    assert watch.unsure(2.0, HIGH_SIGMA_RATIO * 1.5) is True
    assert watch.unsure(math.nan, 0.01) is True  # nothing to trust
    assert watch.unsure(None, None) is None  # a model without σ heads is not counted
    assert not any(watch.observe(n / FPS, None, None) for n in range(100))


def _result(heading_deg: float, version: str) -> PerceptionResult:
    return PerceptionResult(heading_deg, 0.5, 2.0, 0.03, 0.0, version)


def test_a_candidate_that_fails_its_shadow_fires_once_it_leaves_the_slot() -> None:
    judge = ShadowJudge(ShadowThresholds(min_frames=2, min_distance_m=0.0))
    live = SimpleNamespace(shadow=(object(), judge))
    watch = ShadowFailWatch()
    assert watch.observe(live) is None
    judge.observe(_result(1.0, "a"), _result(math.nan, "b"), None, None, 5.0, 0.0)
    assert watch.observe(live) is None  # still in the slot: the updater has not judged
    live.shadow = None  # the updater dropped it after its verdict
    reason = watch.observe(live)
    assert reason is not None and "non-finite output" in reason
    assert watch.observe(live) is None  # once


def test_a_candidate_replaced_before_its_verdict_fires_nothing() -> None:
    pending = ShadowJudge(ShadowThresholds(min_frames=2, min_distance_m=0.0))
    live = SimpleNamespace(shadow=(object(), pending))
    watch = ShadowFailWatch()
    watch.observe(live)
    live.shadow = (object(), ShadowJudge())  # a newer deploy: the first was pending
    assert watch.observe(live) is None
    live.shadow = None
    assert watch.observe(live) is None
