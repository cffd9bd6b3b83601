"""Robots of other sizes: the scenario's body, and datasets that draw a size per run."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cropfollow.camera import Camera
from cropfollow.rows import label_from_annotation
from sim.dataset import MAX_LATERAL_M, ZigZagDriver, write_dataset
from sim.dataset_robot import ROBOT_COLUMNS, ROBOT_TRACK_M, RobotSize, draw_robot_size
from sim.robot import BODY_LENGTH_M, BODY_WIDTH_M, TRACK_M, BodyState, SkidSteer
from sim.scenario import ScenarioError, scenario_from_dict


def test_terrasentias_track_gives_the_default_robot() -> None:
    size = RobotSize(TRACK_M)
    assert size.body_width_m == pytest.approx(BODY_WIDTH_M)
    assert size.body_length_m == pytest.approx(BODY_LENGTH_M)
    assert size.camera_forward_m == pytest.approx(0.25)  # sim/scenario.py camera.forward_m
    assert size.max_weave_m(MAX_LATERAL_M) == pytest.approx(MAX_LATERAL_M)
    wide = RobotSize(0.45)
    assert wide.max_weave_m(MAX_LATERAL_M) == pytest.approx(MAX_LATERAL_M - 0.5 * (0.51 - 0.32))
    assert RobotSize(1.0).max_weave_m(MAX_LATERAL_M) == 0.05  # still weaves a little
    draws = [draw_robot_size(np.random.default_rng(i)).track_m for i in range(200)]
    assert ROBOT_TRACK_M[0] <= min(draws) < 0.23 and 0.42 < max(draws) <= ROBOT_TRACK_M[1]


def test_the_body_uses_the_scenarios_size() -> None:
    sc = scenario_from_dict(
        {"base": "late-straight", "robot": {"track_m": 0.4, "body_width_m": 0.5}}
    )
    body = SkidSteer(BodyState(0.0, 0.0, 0.0), track_m=sc.robot.track_m, body_width_m=0.5)
    body.state.speed_mps, body.state.yaw_rate_radps = 0.5, 1.0
    left, right = body.wheel_speeds_mps()
    assert right - left == pytest.approx(1.5 * 0.4)  # skid factor × track × ω
    point = np.array([[0.0, 0.22]])  # 0.22 m to the left: inside a 0.5 m body, not a 0.32 m one
    assert body.footprint_contains(point)[0]
    assert not SkidSteer(BodyState(0.0, 0.0, 0.0)).footprint_contains(point)[0]
    with pytest.raises(ScenarioError, match=r"body_width_m .* less than robot\.track_m"):
        scenario_from_dict({"base": "late-straight", "robot": {"track_m": 0.4}})


def test_a_wider_robot_weaves_less() -> None:
    def widest(max_lateral_m: float) -> float:
        driver = ZigZagDriver(np.random.default_rng(0), 0.6, max_lateral_m=max_lateral_m)
        lateral, seen = 0.0, 0.0
        for _ in range(4000):  # targets are reached in a few steps when lateral follows them
            driver.command(lateral, 0.0, 0.02)
            lateral = driver.target_m
            seen = max(seen, abs(driver.target_m))
        return seen

    assert 0.2 < widest(MAX_LATERAL_M) <= MAX_LATERAL_M
    assert 0.08 < widest(0.1) <= 0.1


def test_a_dataset_with_robot_sizes_records_them_and_labels_stay_exact(tmp_path) -> None:
    scenarios = [scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 12.0}})]
    out = tmp_path / "ds"
    write_dataset(scenarios, 24, out, seed=4, workers=1, frames_per_run=8, randomise_robot=True)
    rows = list(csv.DictReader((out / "labels.csv").open()))
    assert set(ROBOT_COLUMNS) <= set(rows[0])
    tracks = {r["run"]: float(r["robot_track_m"]) for r in rows}
    assert len(set(tracks.values())) == 3  # each run its own robot
    for r in rows:
        size = RobotSize(float(r["robot_track_m"]))
        assert float(r["camera_forward_m"]) == pytest.approx(size.camera_forward_m, abs=1e-4)
    anns = [json.loads(line) for line in (out / "annotations.jsonl").open()]
    for r, a in zip(rows, anns, strict=True):
        label = label_from_annotation(a, Camera.default())
        assert label.heading_deg == pytest.approx(float(r["heading_deg"]), abs=0.05)
        assert label.distance_ratio == pytest.approx(float(r["distance_ratio"]), abs=0.002)
    plain = tmp_path / "plain"
    write_dataset(scenarios, 8, plain, seed=4, workers=1, frames_per_run=8)
    assert not set(ROBOT_COLUMNS) & set(next(csv.DictReader((plain / "labels.csv").open())))
