"""Closed loop on rendered frames with the shipped network, through a long gap in one row:
the robot either stays in its lane (on odometry, the gyro and the row it still sees) or stops
and asks for help, naming the row it cannot see; it never leaves the lane believing it is
centred ("blind-but-confident"). With the canopy open the shipped sim-0.4 follows the row that
is there: where its main network (sim-0.2's) sees one row, its one-row network (sim-0.3's,
trained on frames with a row missing) answers, and the agent trusts that answer from one row;
under a closed canopy, with both rows gone, the robot stops and asks."""

from __future__ import annotations

import numpy as np
import pytest

from sim.closed_loop import DEFAULT_MODEL, LoopSpec, run_loop
from sim.scenario import load_scenario

pytestmark = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")

LEAVES_LANE = ("lane_departure", "stalk_contact")


def _gap_run(seed: int, distance_m: float):  # type: ignore[no-untyped-def]
    return run_loop(
        LoopSpec(
            load_scenario("early-long-gaps"),
            perception="model",
            distance_m=distance_m,
            seed=seed,
        )
    )


def _check_never_leaves_the_lane_believing_it_is_centred(result, row: str) -> None:  # type: ignore[no-untyped-def]
    causes = [iv["cause"] for iv in result.interventions]
    assert not any(c in LEAVES_LANE for c in causes), result.interventions
    off = np.abs(np.asarray(result.trace["offset_m"]))
    half = np.asarray(result.trace["half_width_m"])
    assert (off < half).all()  # the body centre stayed between the rows throughout
    asks = [iv for iv in result.interventions if iv["cause"] == "stalled"]
    assert asks, "the robot drove through the gap without stopping to ask"
    # the reason names the missing row (the other may be named too: as the gap comes into
    # view the network misplaces both)
    assert all(iv["note"].startswith("cannot see the") and row in iv["note"] for iv in asks), asks
    assert result.updates.get("row_not_seen", 0) > 0  # results in the gap were not fused


def _check_follows_the_row_that_is_there(result, metres_alone: float) -> None:  # type: ignore[no-untyped-def]
    assert result.interventions == [], result.interventions
    off = np.abs(np.asarray(result.trace["offset_m"]))
    half = np.asarray(result.trace["half_width_m"])
    # the body centre stayed well inside: a body's half width (0.15 m) and a stalk's from
    # the row line, against 0.34–0.38 m to it when sim-0.2's one-row results were fused
    assert (off < half - 0.2).all(), float(off.max())
    # on results fused from the right row, not on odometry alone (20 FPS at 0.6 m/s)
    alone = result.updates.get("row_alone", 0)
    assert alone > metres_alone * 20 / 0.6 * 0.5, result.updates
    # where the main network's result sees neither row (a frame or two as the gap's edge
    # passes), a coast from the lane line bridges it: short, and never the most of the gap
    # (seeds 4 and 0: one coast each, 26 and 37 results against 177 and 371 from one row)
    assert len(result.coasts) <= 1 and result.updates.get("row_not_seen", 0) < alone / 4


def test_left_row_missing_for_8_m_the_robot_follows_the_right_row() -> None:
    # early-long-gaps, seed 4: the left row is missing from 2.8 m to 10.7 m (sim-0.2 alone,
    # not trusted from one row, stopped and asked at 4-5 m: the test at 1097b80)
    result = _gap_run(seed=4, distance_m=12.0)
    _check_follows_the_row_that_is_there(result, metres_alone=7.9)


@pytest.mark.slow
def test_left_row_missing_for_13_m_the_robot_follows_the_right_row() -> None:
    # early-long-gaps, seed 0: the left row is missing from 7.6 m to 20.6 m; before the
    # visibility check the network said d ≈ 0.4–0.6 with σ under safety's limits while the
    # robot drifted to the missing row and left the lane at 13.5 m (docs/perception.md);
    # sim-0.2's one-row results, fused, bent the heading 5-7° towards the gap
    result = _gap_run(seed=0, distance_m=22.0)
    _check_follows_the_row_that_is_there(result, metres_alone=13.0)


@pytest.mark.slow
def test_late_corn_both_rows_missing_the_robot_stops_and_asks() -> None:
    # heldout-long-gaps (late corn), seed 4: the right row is missing from 5.1 m to 23.1 m
    # and the left one from 14.4 m on, so neither is there from 14.4 m to 23.1 m; before the
    # fix the robot left its lane at 18.8 m believing d ≈ ½ (docs/perception.md)
    result = run_loop(
        LoopSpec(load_scenario("heldout-long-gaps"), perception="model", distance_m=25.0, seed=4)
    )
    _check_never_leaves_the_lane_believing_it_is_centred(result, "left and right")
