"""Process replay (after openpilot's) on a committed run log: the estimator re-run on the
logged inputs and perception results must give the logged states, so a change in estimation
shows as a diff here.

The reference log is tests/data/reference-run.mcap; regenerate it (only for an intended
change to the estimator, said so in the commit) with

    .venv/bin/python tests/data/make_reference_run.py
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from robot_agent.estimator import EstimatorConfig
from robot_agent.records import ControlLogRecord, InputRecord, PerceptionRecord, RunMeta
from robot_agent.replay import replay
from robot_agent.run_log import read_log

REFERENCE = Path(__file__).resolve().parents[1] / "data" / "reference-run.mcap"


def test_the_reference_log_is_small_and_typed() -> None:
    assert REFERENCE.stat().st_size < 200_000
    msgs = read_log(REFERENCE)
    meta = msgs[0][1]
    assert isinstance(meta, RunMeta) and meta.scenario == "late-straight" and meta.seed == 7
    kinds = [type(m) for _, m in msgs]
    assert kinds.count(ControlLogRecord) > 50 and kinds.count(PerceptionRecord) > 50
    assert kinds.count(InputRecord) == kinds.count(ControlLogRecord)


def test_replay_of_the_reference_log_reproduces_its_outputs() -> None:
    msgs = read_log(REFERENCE)
    report = replay(REFERENCE)
    fused = sum(1 for _, m in msgs if isinstance(m, PerceptionRecord) and m.outcome is not None)
    assert report.control_steps == sum(1 for _, m in msgs if isinstance(m, ControlLogRecord))
    assert report.fused == fused
    assert report.identical, report.lines()


@pytest.mark.parametrize(
    "change",
    [
        {"q_per_step": (0.01, 0.01, 0.1, 0.1)},  # ten times the process noise
        {"gate_chi2": 2.0},  # a far tighter gate
        {"lane_width_m": 0.70},
    ],
)
def test_a_change_in_estimation_shows_as_a_diff(change: dict[str, object]) -> None:
    meta = read_log(REFERENCE)[0][1]
    assert isinstance(meta, RunMeta)
    config = replace(EstimatorConfig(lane_width_m=meta.lane_width_m), **change)  # type: ignore[arg-type]
    report = replay(REFERENCE, config=config)
    assert not report.identical
    assert report.max_heading_diff_deg > 1e-6 or report.outcome_changes > 0


def test_a_run_through_a_gap_replays_exactly_coast_rewind_and_one_row_included(
    tmp_path: Path,
) -> None:
    """early-long-gaps seed 4 with the shipped model: the left row missing for 8 m, followed
    on the right row (σ widened), one coast from the lane line (a rewind). The agent logs
    what it gave the estimator and where it rewound, so the replay is exact; before it did,
    the same run replayed with 26 decisions changed and |Δφ| up to 2.1° (the agent's rewind
    and the widened σ were not in the log)."""
    from sim.closed_loop import DEFAULT_MODEL, LoopSpec, run_loop
    from sim.scenario import load_scenario

    if not DEFAULT_MODEL.is_file():
        pytest.skip("the shipped model is absent")
    log = tmp_path / "gap.mcap"
    spec = LoopSpec(
        load_scenario("early-long-gaps"), perception="model", distance_m=12.0, seed=4, log_path=log
    )
    result = run_loop(spec)
    assert result.coasts and result.updates.get("row_alone", 0) > 0  # what the test is about
    msgs = [m for _, m in read_log(log)]
    records = [m for m in msgs if isinstance(m, PerceptionRecord)]
    alone = [r for r in records if r.row_alone]
    assert len(alone) == result.updates["row_alone"]
    assert all(r.one_row and r.given and r.canopy_closed is False for r in alone)
    # widened from one row (robot_agent.agent ONE_ROW_SIGMA_SCALE_*)
    assert all(r.given_sigma_ratio > r.sigma_ratio for r in alone)  # type: ignore[operator]
    assert sum(r.rewound for r in records) == len(result.coasts)
    assert sum(1 for r in records if r.given is False) == result.updates["row_not_seen"]
    assert any(isinstance(m, InputRecord) and m.coasting for m in msgs)
    report = replay(log)
    assert report.rewinds == len(result.coasts)
    assert report.fused == sum(1 for r in records if r.given)
    assert report.identical, report.lines()
    # and a change still shows: a far tighter gate
    meta = msgs[0]
    assert isinstance(meta, RunMeta)
    tight = replace(EstimatorConfig(lane_width_m=meta.lane_width_m), gate_chi2=2.0)
    assert not replay(log, config=tight).identical
