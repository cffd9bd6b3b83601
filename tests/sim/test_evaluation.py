"""The evaluation writes the paper's tables from paired runs, with intervals and plots."""

from __future__ import annotations

import json
import math

from sim.closed_loop import LoopSpec, run_loop
from sim.evaluation import EvalConfig, run_eval
from sim.scenario import scenario_from_dict


def test_eval_tables_pair_systems_on_the_same_fields(tmp_path) -> None:
    sc = scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 8.0}})
    config = EvalConfig((sc,), seeds=(0,), distance_m=4.0, studies=("systems", "gaps"))
    metrics = run_eval(config, tmp_path)
    report = (tmp_path / "report.md").read_text()
    assert "(i) Interventions by growth stage" in report and "(iv) Gap crossing" in report
    cells = metrics["tables"]["systems"]
    assert {(c["system"], c["IMU"]) for c in cells} == {
        ("lidar", "with"),
        ("lidar", "without"),
        ("cropfollow", "with"),
        ("cropfollow", "without"),
    }
    # paired: every system drove the very same fields (one 8 m row each at 4 m a run) ...
    fields = {tuple(c["fields"]) for c in cells}
    assert len(fields) == 1 and len(next(iter(fields))) == 1
    # ... and another seed is another field, so the pairing is not a constant
    other = run_loop(LoopSpec(sc, distance_m=1.0, seed=1))
    assert tuple(other.field_seeds) not in fields
    for c in cells:
        lo, hi = c["m_per_intervention_95"]
        assert lo <= c["m_per_intervention"] <= hi
    assert metrics["headline"]["distance_m"] > 3.5
    # the paper's claims on the systems table, per growth stage, in the report below it
    claims = metrics["orderings"]["systems"]["late"]
    assert set(claims) == {
        "cropfollow_vs_lidar_with_imu",
        "cropfollow_vs_lidar_without_imu",
        "imu_cropfollow",
        "imu_lidar",
    }
    by = {(c["system"], c["IMU"]): c for c in cells}
    assert claims["imu_lidar"]["count"] == [
        by[("lidar", "without")]["interventions"],
        by[("lidar", "with")]["interventions"],
    ]
    assert report.index("### The paper's orderings") > report.index("(i) Interventions")
    assert list((tmp_path / "trajectories").glob("*.png")) and "![" in report
    json.loads((tmp_path / "metrics.json").read_text())  # infinities written as null: valid JSON


def test_a_system_that_could_not_run_is_reported_so_without_an_rmse(tmp_path) -> None:
    """LiDAR in early corn only stands and is pushed: its metres are people's, not driven."""
    sc = scenario_from_dict({"base": "early-straight", "rows": {"row_length_m": 8.0}})
    config = EvalConfig((sc,), seeds=(0,), distance_m=3.0, studies=("systems",), workers=1)
    metrics = run_eval(config, tmp_path)
    cells = {(c["system"], c["IMU"]): c for c in metrics["tables"]["systems"]}
    lidar, camera = cells[("lidar", "with")], cells[("cropfollow", "with")]
    assert lidar["could_run"] is False and lidar["pushed_m"] >= 2.5 > lidar["distance_m"]
    assert math.isnan(lidar["cross_track_rmse_m"])
    written = json.loads((tmp_path / "metrics.json").read_text())["tables"]["systems"]
    assert [c["cross_track_rmse_m"] for c in written if c["system"] == "lidar"] == [None, None]
    assert camera["could_run"] is True and camera["pushed_m"] == 0 and camera["distance_m"] > 2.5
    rows = [r for r in (tmp_path / "report.md").read_text().splitlines() if "| lidar | with |" in r]
    assert len(rows) == 1 and "could not run" in rows[0] and "| — |" in rows[0]
    report = (tmp_path / "report.md").read_text()
    assert "an error model of the network's overall median and p95 errors" in report


def test_the_headline_study_drives_cropfollow_alone_and_judges_the_target_given(tmp_path) -> None:
    sc = scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 8.0}})
    config = EvalConfig((sc,), seeds=(0, 1), distance_m=3.0, studies=("headline",), target_m=500)
    metrics = run_eval(config, tmp_path)
    (cell,) = metrics["tables"]["headline"]
    assert cell["scenario"] == sc.name and cell["runs"] == 2 and cell["distance_m"] > 5.5
    assert metrics["headline"]["target_m"] == 500 and metrics["headline"]["distance_m"] > 5.5
    report = (tmp_path / "report.md").read_text()
    assert "CropFollow with IMU, by scenario" in report and "target ≥ 500 m" in report
    assert "lidar" not in report  # the other systems are not driven


def test_the_frame_rate_study_judges_the_papers_orderings(tmp_path) -> None:
    sc = scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 8.0}})
    config = EvalConfig((sc,), seeds=(0,), distance_m=2.0, studies=("fps",), workers=1)
    metrics = run_eval(config, tmp_path)
    cells = metrics["tables"]["fps"]
    assert len(cells) == 8
    o = metrics["orderings"]["fps"]
    assert o["imu"]["count"] == [
        sum(c["interventions"] for c in cells if c["IMU"] == k) for k in ("without", "with")
    ]
    assert o["frame_rate"]["with"]["fps"] == [22.0, 10.0, 5.0, 2.3]
    assert o["frame_rate"]["without"]["distance_m"] == [
        c["distance_m"]
        for f in (22.0, 10.0, 5.0, 2.3)
        for c in cells
        if c["IMU"] == "without" and c["fps"] == f
    ]
    report = (tmp_path / "report.md").read_text()
    table_at = report.index("(ii) CropFollow across frame rates")
    assert report.index("### The paper's orderings") > table_at
    assert "interventions at 22/10/5/2.3 FPS" in report
    assert json.loads((tmp_path / "metrics.json").read_text())["orderings"]["fps"]["imu"]["count"]
