"""The agent in lock-step with the simulator: determinism, lane keeping on straight and curved
rows, an intervention it must record, LiDAR in early season, the run log and its replay,
real-time mode."""

from __future__ import annotations

import math

import pytest

from robot_agent.replay import replay
from robot_agent.run_log import read_log
from sim.closed_loop import DEFAULT_MODEL, LoopResult, LoopSpec, loop_metrics, run_loop
from sim.noise_perception import ErrorComponent
from sim.robot import MAX_SPEED_MPS
from sim.scenario import ScenarioError, load_scenario, scenario_from_dict


def _metrics(tmp_path, component_h=(3.0, 0.05), component_d=(0.04, 0.04)) -> object:
    """A small metrics.json in the shape `cropfollow evaluate` writes."""
    import json

    h, d = ErrorComponent(*component_h), ErrorComponent(*component_d)
    path = tmp_path / "metrics.json"
    path.write_text(
        json.dumps(
            {
                "model_l1": {
                    "heading_deg": {"median": h.sigma * 0.6745, "p95": h.sigma * 2.2},
                    "distance_ratio": {"median": d.sigma * 0.6745, "p95": d.sigma * 2.2},
                }
            }
        )
    )
    return path


def test_same_seed_same_run_and_stays_in_lane_on_a_straight_row(tmp_path) -> None:
    sc = load_scenario("late-straight")
    spec = LoopSpec(sc, distance_m=15.0, seed=3, metrics_path=_metrics(tmp_path), fps=20.0)
    a, b = run_loop(spec), run_loop(spec)
    assert a.trace["offset_m"] == b.trace["offset_m"]  # lock-step is deterministic
    assert a.metrics["interventions"] == 0 and a.completed
    assert a.metrics["cross_track_rmse_m"] < 0.08
    assert a.metrics["distance_m"] == pytest.approx(15.0, abs=0.1)


def test_stays_in_lane_on_a_curved_row(tmp_path) -> None:
    spec = LoopSpec(
        load_scenario("late-curved"), distance_m=15.0, seed=1, metrics_path=_metrics(tmp_path)
    )
    r = run_loop(spec)
    assert r.metrics["interventions"] == 0 and r.metrics["cross_track_p95_m"] < 0.15


def test_a_blind_robot_must_record_interventions(tmp_path) -> None:
    # perception errors of ~30° and half a lane: no controller can keep this robot in the lane
    metrics = _metrics(tmp_path, (30.0, 0.3), (0.4, 0.3))
    r = run_loop(LoopSpec(load_scenario("late-straight"), distance_m=10.0, metrics_path=metrics))
    assert r.metrics["interventions"] >= 1
    assert set(r.metrics["interventions_by_cause"]) <= {
        "stalk_contact",
        "lane_departure",
        "stalled",
    }


def test_lidar_cannot_drive_early_season_and_says_why() -> None:
    """Early plants do not reach the scan plane: the robot stops, and every metre is a person
    moving it on."""
    r = run_loop(LoopSpec(load_scenario("early-straight"), system="lidar", distance_m=4.0))
    assert r.metrics["interventions"] >= 3
    assert r.metrics["interventions_by_cause"] == {"stalled": r.metrics["interventions"]}
    assert all("perception stale" in iv["note"] for iv in r.interventions)
    assert r.metrics["m_per_intervention"] <= 1.5
    # the metres people pushed it are not driven metres, and a run that could not drive has
    # no RMSE (a robot standing in the lane centre would score a perfect one)
    m = r.metrics
    assert m["pushed_m"] >= 3.0 and m["covered_m"] >= 4.0
    assert m["distance_m"] == pytest.approx(m["covered_m"] - m["pushed_m"])
    assert m["distance_m"] < m["pushed_m"] and m["could_run"] is False
    assert math.isnan(m["cross_track_rmse_m"]) and math.isnan(m["heading_rmse_deg"])


def test_a_stopped_robot_adds_nothing_to_the_rmse() -> None:
    """Each trajectory sample weighs the metres driven since the last one: standing still in
    the lane centre for most of a run leaves the RMSE of the metres driven."""
    spec = LoopSpec(load_scenario("late-straight"), distance_m=2.0)
    n_still, n_moving = 900, 100
    trace = {
        "distance_m": [0.0] * n_still + [0.02 * (i + 1) for i in range(n_moving)],
        "offset_m": [0.0] * n_still + [0.10] * n_moving,
        "heading_deg": [0.0] * n_still + [-2.0] * n_moving,
        "half_width_m": [0.38] * (n_still + n_moving),
        "driven_m": [0.0] * n_still + [0.02 * (i + 1) for i in range(n_moving)],
    }
    r = LoopResult(spec, 2.0, [], trace, [1.0], {}, 100.0, 1.0, True)
    m = loop_metrics(r)
    assert m["cross_track_rmse_m"] == pytest.approx(0.10)
    assert m["cross_track_p95_m"] == pytest.approx(0.10)
    assert m["heading_rmse_deg"] == pytest.approx(2.0)
    assert m["could_run"] is True and m["distance_m"] == 2.0


def test_speeds_the_body_cannot_reach_are_refused_with_the_limit() -> None:
    with pytest.raises(ValueError, match=rf"top speed is {MAX_SPEED_MPS:g} m/s"):
        LoopSpec(load_scenario("late-straight"), speed_mps=MAX_SPEED_MPS + 0.1)
    with pytest.raises(ScenarioError, match=r"robot.speed_mps = 2 is out of range .*top speed"):
        scenario_from_dict({"robot": {"speed_mps": 2.0}})


def test_the_papers_top_speed_is_driven_and_reported(tmp_path) -> None:
    """--speed 1.4 (the paper's speed study) drives 1.4 m/s less the wheels' slip, and the
    metrics say the speed driven beside the one commanded."""
    sc = load_scenario("late-straight")
    r = run_loop(LoopSpec(sc, distance_m=20.0, speed_mps=1.4, metrics_path=_metrics(tmp_path)))
    m = r.metrics
    assert m["speed_mps"] == 1.4
    # start-up included: within 6% below the commanded speed less slip (it was 1.16 when the
    # body clamped at 1.2 m/s)
    assert 0.94 * 1.4 * (1 - sc.robot.speed_slip) <= m["driven_speed_mps"] <= 1.4


def test_lidar_drives_late_season_rows() -> None:
    sc = scenario_from_dict({"base": "late-straight", "seed": 5})
    r = run_loop(LoopSpec(sc, system="lidar", distance_m=6.0))
    assert r.metrics["distance_m"] > 5.0 and r.metrics["perception_updates"] > 100


def test_run_log_replays_identically(tmp_path) -> None:
    log = tmp_path / "run.mcap"
    run_loop(
        LoopSpec(
            load_scenario("late-straight"),
            distance_m=6.0,
            metrics_path=_metrics(tmp_path),
            log_path=log,
        )
    )
    topics = {t for t, _ in read_log(log)}
    assert {"/meta", "/input", "/perception", "/control"} <= topics
    report = replay(log)
    assert report.identical and report.control_steps > 100 and report.fused > 50


def test_replay_notices_a_changed_estimator(tmp_path) -> None:
    log = tmp_path / "run.mcap"
    run_loop(
        LoopSpec(
            load_scenario("late-straight"),
            distance_m=4.0,
            metrics_path=_metrics(tmp_path),
            log_path=log,
        )
    )
    from robot_agent.estimator import EstimatorConfig

    # the same filter with ten times the process noise
    changed = EstimatorConfig(q_per_step=(0.01, 0.01, 0.1, 0.1), lane_width_m=0.76)
    report = replay(log, config=changed)
    assert not report.identical and report.max_heading_diff_deg > 1e-6


def test_bad_log_is_refused_with_a_message(tmp_path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError, match="not a readable MCAP"):
        replay(bad)
    with pytest.raises(ValueError, match="no such run log"):
        replay(tmp_path / "missing.mcap")


def test_real_time_mode_drives_with_threads_on_a_wall_clock(tmp_path) -> None:
    """The world steps at real time in its own thread; the agent runs its perception thread
    and control loop on the world's clock and keeps the robot in the lane."""
    from sim.noise_perception import ErrorModel, NoisePerceiver
    from sim.realtime import run_realtime

    errors = ErrorModel.from_metrics(_metrics(tmp_path))

    def make(world, lock):
        noise = NoisePerceiver(world, errors)

        def run(frame):
            with lock:
                return noise(frame)

        return run

    r = run_realtime(load_scenario("late-straight"), make, 3.0, render_frames=False)
    assert r.world.distance_m > 1.0 and not r.world.interventions
    assert r.agent.control_ms and r.agent.updates  # both threads ran
    assert r.agent.command_latency_ms  # frames reached the motors
    assert r.agent.safety.state in ("nominal", "slow")


def test_real_time_mode_writes_an_intact_run_log(tmp_path) -> None:
    """The perception thread logs frames and results while the control thread logs steps:
    the log reads back whole, in one order, every record of its type."""
    from robot_agent.agent import AgentConfig
    from robot_agent.records import (
        CameraRecord,
        ControlLogRecord,
        InputRecord,
        PerceptionRecord,
        RunMeta,
    )
    from robot_agent.run_log import RunLog
    from sim.noise_perception import ErrorModel, NoisePerceiver
    from sim.realtime import run_realtime

    errors = ErrorModel.from_metrics(_metrics(tmp_path))

    def make(world, lock):
        noise = NoisePerceiver(world, errors)

        def run(frame):
            with lock:
                return noise(frame)

        return run

    path = tmp_path / "rt.mcap"
    with RunLog(path, {"lane_width_m": 0.76, "scenario": "late-straight"}) as log:
        r = run_realtime(
            load_scenario("late-straight"),
            make,
            2.0,
            render_frames=True,  # frames with pixels: the perception thread writes /camera
            config=AgentConfig(log_frame_every=1),
            log=log,
        )
    msgs = read_log(path)
    assert [m.seq for _, m in msgs] == list(range(len(msgs)))  # none lost, none repeated
    kinds = {type(m) for _, m in msgs}
    assert {RunMeta, CameraRecord, PerceptionRecord, InputRecord, ControlLogRecord} <= kinds
    controls = [m for _, m in msgs if isinstance(m, ControlLogRecord)]
    inputs = [m for _, m in msgs if isinstance(m, InputRecord)]
    assert len(controls) == len(inputs) == len(r.agent.control_ms)  # one input per step
    stamps = [m.stamp_s for m in controls]
    assert stamps == sorted(stamps)
    frames = [m.frame_seq for _, m in msgs if isinstance(m, CameraRecord)]
    assert frames == sorted(set(frames))  # each frame once, in capture order
    results = [m for _, m in msgs if isinstance(m, PerceptionRecord)]
    assert len([m for m in results if m.outcome is not None]) == len(r.agent.updates)


def test_shipped_defaults_work_from_any_directory_and_a_missing_file_is_named(
    tmp_path, monkeypatch
) -> None:
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL

    assert all(
        p.is_absolute() and p.is_file() for p in (DEFAULT_MODEL, DEFAULT_KEY, DEFAULT_METRICS)
    )
    monkeypatch.chdir(tmp_path)  # not the repository root
    r = run_loop(LoopSpec(load_scenario("early-straight"), distance_m=1.0))
    assert r.completed
    with pytest.raises(
        ValueError, match=r"metrics .*missing\.json does not exist: give one with --metrics"
    ):
        run_loop(
            LoopSpec(
                load_scenario("early-straight"),
                distance_m=1.0,
                metrics_path=tmp_path / "missing.json",
            )
        )


def test_on_a_9_m_s_curve_the_reference_bends_with_the_row() -> None:
    """The paper's straight reference swings the robot wide of every bend; the row's
    curvature, estimated from successive results, keeps it within 5 cm of the lane centre."""
    sc = load_scenario("heldout-scurve-9m")
    cut = {}
    for follow in (False, True):
        spec = LoopSpec(sc, system="oracle", distance_m=24.0, fps=20.0, follow_curvature=follow)
        m = run_loop(spec).metrics
        assert m["interventions"] == 0
        cut[follow] = m["corner_cut_m"]
    assert cut[False] < -0.05  # outside the bends by more than 5 cm
    assert abs(cut[True]) < 0.05


def test_the_reference_bends_by_default_only_where_phi_is_the_tangents() -> None:
    sc = load_scenario("heldout-scurve-9m")
    assert LoopSpec(sc).curved_reference  # the error model: φ against the row's tangent
    assert LoopSpec(sc, system="oracle").curved_reference
    assert not LoopSpec(sc, perception="model").curved_reference  # the network leans already
    assert LoopSpec(sc, perception="model", follow_curvature=True).curved_reference
    assert not LoopSpec(sc, follow_curvature=False).curved_reference


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")
def test_on_pixels_a_straight_reference_cuts_the_9_m_s_curve_less() -> None:
    """The network's φ on a bend already leans into it: bending the reference too cuts the
    corner twice (docs/control.md, "The curved reference on rendered frames")."""
    sc = load_scenario("heldout-scurve-9m")
    cut = {}
    for follow in (False, True):
        spec = LoopSpec(sc, perception="model", distance_m=30.0, fps=20.0, follow_curvature=follow)
        m = run_loop(spec).metrics
        cut[follow] = m["corner_cut_m"]
    assert abs(cut[False]) < 0.05 < cut[True], cut


def test_the_row_check_is_told_the_scenarios_lane_and_camera_height() -> None:
    from sim.closed_loop import sim_visibility

    v = sim_visibility(LoopSpec(load_scenario("heldout-narrow-060")))
    assert (v.lane_width_m, v.camera_height_m) == (0.60, 0.32)
    wide = scenario_from_dict({"base": "late-straight", "crop": {"row_spacing_m": 0.9}})
    assert sim_visibility(LoopSpec(wide)).lane_width_m == 0.9
