"""The simulator's truth log: one record per frame the agent reads, whose annotation labels
back to the recorded φ and d through the ground-truthing geometry, and which names every
frame of the run's clips (the flywheel demo's automatic labeller matches them by stamp)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cropfollow.camera import Camera
from cropfollow.rows import label_from_annotation
from robot_agent.clips.clipfile import read_clip
from sim.closed_loop import LoopSpec, run_loop
from sim.scenario import load_scenario
from sim.truth_log import TruthLog, read_truth
from tests.robot_agent.clips.test_sim_clips import _blind_metrics, _keeper

HEADING_TOL_DEG = 0.05  # the ground-truthing round trip's tolerance (docs/ground-truthing.md)
RATIO_TOL = 0.002


def test_every_frame_read_has_its_truth_and_the_clips_frames_are_among_them(
    tmp_path: Path,
) -> None:
    keeper = _keeper(tmp_path)
    spec = LoopSpec(
        load_scenario("late-straight"), distance_m=2.0, metrics_path=_blind_metrics(tmp_path)
    )
    with TruthLog(tmp_path / "truth" / "run.jsonl") as truth:
        result = run_loop(spec, clips=keeper.tap, truth=truth)
    records = read_truth(tmp_path / "truth" / "run.jsonl")
    fps = spec.scenario.camera.fps
    assert len(records) == pytest.approx(result.sim_time_s * fps, abs=3)
    stamps = [r["stamp_s"] for r in records]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    camera = Camera.default()
    labelled = 0
    for r in records[::10]:
        if r["annotation"] is None:
            continue
        label = label_from_annotation(r["annotation"], camera)
        assert label.heading_deg == pytest.approx(r["heading_deg"], abs=HEADING_TOL_DEG)
        assert label.distance_ratio == pytest.approx(r["distance_ratio"], abs=RATIO_TOL)
        labelled += 1
    assert labelled >= 0.8 * len(records[::10])
    (entry,) = keeper.store.entries()
    meta, _ = read_clip(keeper.store.path(entry.sha256))
    by_stamp = {r["stamp_s"]: r for r in records}
    assert all(f.stamp_s in by_stamp for f in meta.frames)


def test_the_run_is_the_same_with_or_without_the_truth_log(tmp_path: Path) -> None:
    spec = LoopSpec(
        load_scenario("late-straight"), distance_m=2.0, metrics_path=_blind_metrics(tmp_path)
    )
    with TruthLog(tmp_path / "t.jsonl") as truth:
        logged = run_loop(spec, truth=truth)
    plain = run_loop(spec)
    assert logged.interventions == plain.interventions
    assert logged.distance_m == plain.distance_m
