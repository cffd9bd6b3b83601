"""Crossing 5 m gaps in the lane (issue 17's target: ≥ 90% crossed with no lane departure, no
stalk contact and no stop; the network on rendered frames, 0.6 m/s, 20 FPS, IMU), in
sim/scenarios/gaps-5m.toml (early corn, long gaps of 4.5–5.5 m drawn per row; in no suite).

The shipped safety stops after 2 m without a row; these runs coast up to ``COAST_M`` at
``COAST_SPEED_SCALE`` of the cruise speed (``SafetyConfig``'s ``blind_help_after_m`` and
``blind_speed_scale``), the longer coast the row memory (robot_agent.row_memory) is for."""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import pytest

import robot_agent.agent
from robot_agent.safety import SafetyConfig
from sim.closed_loop import DEFAULT_MODEL, LoopSpec, run_loop
from sim.scenario import load_scenario
from tests.robot_agent.gap_crossing import (
    FIVE_M_GAP_M,
    GapOutcome,
    coast_from_line,
    gap_outcomes,
    lane_gaps,
    measured_model,
    share_interval,
)

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")

SCENARIO = "sim/scenarios/gaps-5m.toml"
MEASURE_SEEDS = tuple(range(24))  # about 24 gaps of 5 m
MEASURE_M = 50.0  # one row field per run (rows are 60 m)
COAST_M = 5.5  # [m] the longest gap drawn
COAST_SPEED_SCALE = 0.8


@pytest.fixture
def coasting(monkeypatch: pytest.MonkeyPatch) -> None:
    """The agent's safety coasts up to COAST_M before it asks."""
    monkeypatch.setattr(
        robot_agent.agent,
        "SafetyConfig",
        partial(SafetyConfig, blind_help_after_m=COAST_M, blind_speed_scale=COAST_SPEED_SCALE),
    )


def _run(seed: int, distance_m: float, candidate: bool = False):  # type: ignore[no-untyped-def]
    """One run of gaps-5m; ``candidate``: with the package the measurement's environment
    names, if any (gap_crossing.measured_model), else the shipped one."""
    scenario = load_scenario(SCENARIO)
    spec = LoopSpec(
        scenario, perception="model", fps=20, speed_mps=0.6, distance_m=distance_m, seed=seed
    )
    if candidate:
        model, key = measured_model()
        spec = replace(spec, model_path=model, key_paths=(key,))
    return run_loop(spec), scenario


def test_the_gap_counter_finds_the_scenarios_long_gaps() -> None:
    from dataclasses import replace

    from sim.closed_loop import _scenario_for

    scenario = load_scenario(SCENARIO)
    gaps = lane_gaps(_scenario_for(LoopSpec(scenario, distance_m=50, seed=7), 0))
    lengths = [g.end_m - g.start_m for g in gaps]
    # drawn 4.5–5.5 m; a plant spacing more on either end, or two overlapping ones merged
    assert gaps and all(m >= 4.4 for m in lengths)
    assert any(m <= FIVE_M_GAP_M for m in lengths)
    assert replace(scenario, seed=1).gaps.long_length_max_m == 5.5


@pytest.mark.usefixtures("coasting")
def test_a_5_m_gap_in_the_left_row_is_crossed_in_the_lane() -> None:
    # seed 7: the left row is missing from 4.9 m to 9.7 m
    result, scenario = _run(seed=7, distance_m=11.0)
    (outcome,) = [o for o in gap_outcomes(result, scenario) if o.gap.start_m > 4.0]
    assert outcome.gap.rows == ("left",) and outcome.gap.end_m - outcome.gap.start_m > 4.5
    assert outcome.crossed, outcome.causes
    assert result.interventions == []
    assert result.updates.get("row_not_seen", 0) > 20  # it crossed on odometry, not on guesses
    # the coast began as the row was lost, a metre or two before the gap's first missing plant
    assert [c for c in result.coasts if 2.5 <= c["s_m"] <= 9.7], result.coasts


@pytest.mark.slow
@pytest.mark.parametrize("seed", MEASURE_SEEDS)
def test_gaps_of_5_m_crossed(seed: int, gap_tally: list[GapOutcome]) -> None:
    """One run per seed with the shipped safety (a coast from the lane line goes on for
    5.5 m, one without it asks after 2 m; a network trusted from one row follows the other
    row); the share over all seeds is printed by ``gap_tally``'s teardown (``pytest -m slow
    -s tests/robot_agent/test_gap_crossing.py``). The shipped model, or the candidate that
    ``CROPFOLLOW_MEASURE_MODEL`` and ``CROPFOLLOW_MEASURE_KEY`` name."""
    result, scenario = _run(seed, MEASURE_M, candidate=True)
    outcomes = gap_outcomes(result, scenario)
    for o in outcomes:
        line = coast_from_line(result, o.gap)
        start = {True: "from the lane line", False: "without the lane line", None: "no coast"}
        print(
            f"seed {seed}: gap {o.gap.start_m:.1f}–{o.gap.end_m:.1f} m "
            f"({o.gap.end_m - o.gap.start_m:.1f} m, {' and '.join(o.gap.rows)}; "
            f"{start[line]}): {'crossed' if o.crossed else ', '.join(o.causes)}"
        )
        gap_tally.append((o, line))


@pytest.fixture(scope="module")
def gap_tally():  # type: ignore[no-untyped-def]
    tally: list[tuple[GapOutcome, bool | None]] = []
    yield tally
    five = [o for o, _ in tally if o.gap.end_m - o.gap.start_m <= FIVE_M_GAP_M]
    longer = [o for o, _ in tally if o.gap.end_m - o.gap.start_m > FIVE_M_GAP_M]
    for line, words in ((True, "from the lane line"), (False, "without it")):
        group = [
            o for o, lined in tally if lined is line and o.gap.end_m - o.gap.start_m <= FIVE_M_GAP_M
        ]
        if group:
            print(
                f"5 m gaps coasted {words}: {sum(o.crossed for o in group)} of {len(group)} crossed"
            )
    if five:
        crossed = sum(o.crossed for o in five)
        lo, hi = share_interval(crossed, len(five))
        print(
            f"\n5 m gaps crossed in the lane without a stop: {crossed} of {len(five)} "
            f"({crossed / len(five):.0%}; 95%: {lo:.0%}–{hi:.0%})"
        )
    for name, group in (("5 m gaps", five), ("longer (overlapping) gaps", longer)):
        left = sum(any(c in ("lane_departure", "stalk_contact") for c in o.causes) for o in group)
        stops = sum("stalled" in o.causes for o in group)
        print(f"{name}: {len(group)}, lane departure or stalk contact in {left}, a stop in {stops}")
