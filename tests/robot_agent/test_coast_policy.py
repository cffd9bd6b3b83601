"""The agent's coast policy through a gap, on the simulator with perfect perception that does
not see the rows it is told to miss (its results say so, as the network's visibility check
would). Neither row seen: a coast that begins from the row memory's lane line with the
canopy open drives on for ``BLIND_HELP_AFTER_LINE_M``, one under a closed canopy or without
the line asks for help after ``BLIND_HELP_AFTER_M`` (robot_agent.safety,
robot_agent.agent._rewind). One row seen with the canopy open: the agent fuses its results
and follows that row, slower, for up to ``ONE_ROW_HELP_AFTER_M``."""

from __future__ import annotations

from dataclasses import replace

import pytest

import sim.closed_loop
from robot_agent.records import Observation
from sim.closed_loop import LoopSpec, run_loop
from sim.scenario import load_scenario
from sim.world import START_S_M

SCENARIO = "sim/scenarios/gaps-5m.toml"
# gaps-5m seed 9: the left row is missing from 25.2 to 30.3 m of the run, nothing else is
# missing before it (tests/robot_agent/gap_crossing.lane_gaps). The scripted blindness: 4 m
# of it, from a metre before the gap (where the visibility check loses a row); with the
# safety's hysteresis (found again below a quarter of a metre's results) the coast is
# about 4.8 m: more than 2 m, less than 5.5 m.
SEED = 9
BLIND_M = (24.2, 28.2)


def _blind_oracle(canopy_closed: bool, blind_m: tuple[float, float], both: bool = True):  # type: ignore[no-untyped-def]
    """The closed loop's oracle, with the left row's visibility (``both``: and the right
    row's) 0 while the camera is in ``blind_m`` (metres of the run)."""
    plain = sim.closed_loop._oracle

    def oracle(world):  # type: ignore[no-untyped-def]
        see = plain(world)

        def run(frame) -> Observation | None:  # type: ignore[no-untyped-def]
            obs = see(frame)
            if obs is None:
                return None
            s = world.truth(annotation=False).s_m - START_S_M
            blind = blind_m[0] <= s <= blind_m[1]
            seen = 0.0 if blind else 1.0
            return replace(
                obs,
                row_visibility=(seen, seen if both else 1.0),
                canopy_closed=canopy_closed,
            )

        return run

    return oracle


def _run(monkeypatch: pytest.MonkeyPatch, canopy_closed: bool, blind_m=BLIND_M, both=True):  # type: ignore[no-untyped-def]
    monkeypatch.setattr(sim.closed_loop, "_oracle", _blind_oracle(canopy_closed, blind_m, both))
    spec = LoopSpec(
        load_scenario(SCENARIO), system="oracle", speed_mps=0.6, distance_m=33.0, seed=SEED
    )
    return run_loop(spec)


def test_an_open_canopy_coast_from_the_line_crosses_a_5_m_gap(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    result = _run(monkeypatch, canopy_closed=False)
    assert [c["from_line"] for c in result.coasts] == [True]
    assert result.interventions == [], result.interventions
    assert result.updates.get("row_not_seen", 0) > 100  # about 4 m of results left unfused


def test_under_a_closed_canopy_the_same_coast_asks_after_2_m(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    result = _run(monkeypatch, canopy_closed=True)
    assert [c["from_line"] for c in result.coasts][:1] == [True]  # the line was there
    asks = [iv for iv in result.interventions if iv["cause"] == "stalled"]
    assert asks and asks[0]["note"].startswith("cannot see the left and right rows for 2.0 m"), asks
    assert BLIND_M[0] + 1.0 < asks[0]["s_m"] < BLIND_M[0] + 2.5


def test_a_gap_too_soon_after_the_start_for_the_line_asks_after_2_m(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    early = (3.5, 7.5)  # the same blindness 3.5 m into the run: too few results for the line
    result = _run(monkeypatch, canopy_closed=False, blind_m=early)
    assert [c["from_line"] for c in result.coasts][:1] == [False]
    asks = [iv for iv in result.interventions if iv["cause"] == "stalled"]
    assert asks and asks[0]["note"].startswith("cannot see the left and right rows for 2.0 m"), asks


def test_with_the_canopy_open_one_row_seen_is_followed_not_coasted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The left row unseen for 4 m (the right one seen): its results are fused from the right
    row, so there is no coast and no rewind; the robot drives on, slower, and asks nothing.
    Under a closed canopy (where perception never sees one row alone) the same script
    coasts and asks after 2 m."""
    result = _run(monkeypatch, canopy_closed=False, both=False)
    assert result.coasts == [] and result.interventions == [], result.interventions
    assert result.updates.get("row_alone", 0) > 100  # about 4 m of results
    assert result.updates.get("row_not_seen", 0) == 0
    closed = _run(monkeypatch, canopy_closed=True, both=False)
    asks = [iv for iv in closed.interventions if iv["cause"] == "stalled"]
    assert asks and asks[0]["note"].startswith("cannot see the left row for 2.0 m"), asks


def _sigma_oracle(sigma_at):  # type: ignore[no-untyped-def]
    """The closed loop's oracle under a closed canopy, its σ of d scripted by ``sigma_at(s,
    k)`` (metres of the run, the result's index) and its visibility judged from it as
    perception does (against the fixed floor)."""
    from robot_agent.row_visibility import visibility_from_sigma

    plain = sim.closed_loop._oracle

    def oracle(world):  # type: ignore[no-untyped-def]
        see = plain(world)
        count = [0]

        def run(frame) -> Observation | None:  # type: ignore[no-untyped-def]
            obs = see(frame)
            if obs is None:
                return None
            count[0] += 1
            sigma = sigma_at(world.truth(annotation=False).s_m - START_S_M, count[0])
            return replace(
                obs,
                sigma_ratio=sigma,
                row_visibility=visibility_from_sigma(sigma),
                canopy_closed=True,
            )

        return run

    return oracle


def test_a_weedy_fields_sigma_over_the_floor_is_not_a_gap_but_both_rows_gone_is(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """σ of d near 0.055 with, from 8 to 20 m, three results in five at 0.086 (over the fixed
    floor 0.08, under the bar the row's level gives): at the floor alone safety would lose
    both rows and ask after 2 m; judged against the level, those results are unsure (not
    fused, UNSURE_MISS of a miss each: 0.36 of the metre), and the robot drives on. Then σ
    0.1 (both rows gone) over BLIND_M: it asks after 2 m."""

    def sigma(s_m: float, k: int) -> float:
        if BLIND_M[0] <= s_m <= BLIND_M[1]:
            return 0.1
        if 8.0 <= s_m <= 20.0 and k % 5 < 3:
            return 0.086
        return 0.055

    monkeypatch.setattr(sim.closed_loop, "_oracle", _sigma_oracle(sigma))
    spec = LoopSpec(
        load_scenario(SCENARIO), system="oracle", speed_mps=0.6, distance_m=33.0, seed=SEED
    )
    result = run_loop(spec)
    asks = [iv for iv in result.interventions if iv["cause"] == "stalled"]
    assert len(asks) == 1, result.interventions
    assert asks[0]["note"].startswith("cannot see the left and right rows for 2.0 m"), asks
    assert BLIND_M[0] + 1.0 < asks[0]["s_m"] < BLIND_M[0] + 2.5
    assert result.updates.get("row_unsure", 0) > 150  # 12 m at 3 in 5 of ~30 results a metre
