"""`cropfollow bench closed-loop`: real-time factors per mode and a sweep against serial."""

from __future__ import annotations

import json

import pytest

from cropfollow_tools.bench.closed_loop import bench_closed_loop, worker_counts
from cropfollow_tools.cli import main
from sim.scenario import scenario_from_dict


def test_the_bench_times_each_mode_and_a_sweep_against_the_serial_run() -> None:
    sc = scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 8.0}})
    r = bench_closed_loop(
        sc, distance_m=2.0, repeats=2, modes=("noise", "oracle"), workers=[2], sweep_runs=2
    )
    assert [m.mode for m in r.modes] == ["noise", "oracle"]
    for m in r.modes:
        assert len(m.sim_s) == 2 and all(s > 2.0 / 0.6 * 0.9 for s in m.sim_s)  # ≈ 2 m at 0.6 m/s
        for rt in (m.realtime, m.realtime_per_cpu):
            assert 0.0 < rt["min"] <= rt["median"] <= rt["max"]
    # 1 worker is added: the serial run each ratio is against
    assert [t.workers for t in r.sweeps] == [1, 2]
    assert all(t.same_results for t in r.sweeps)
    assert r.speedup(r.sweeps[0]) == 1.0 and r.run_slowdown(r.sweeps[0]) == 1.0
    # the runs' own wall times: each within its sweep's, and together at most workers x it
    for t in r.sweeps:
        assert len(t.run_wall_s) == 2 and max(t.run_wall_s) <= t.wall_s[-1]
        assert 0.0 < t.concurrency <= t.workers + 1e-9
    assert r.speedup(r.sweeps[1]) == pytest.approx(r.sweeps[0].median_s / r.sweeps[1].median_s)
    lines = r.lines()
    assert lines[1].startswith("noise") and "per CPU second" in lines[1]
    assert "the serial speed" in lines[-1] and "runs at once" in lines[-1]
    assert lines[-1].endswith("the serial results: identical")
    d = json.loads(json.dumps(r.to_json()))
    assert d["sweeps"][1]["speedup"] == pytest.approx(r.speedup(r.sweeps[1]))


def test_worker_counts_double_up_to_the_cores() -> None:
    assert worker_counts(1) == [1]
    assert worker_counts(2) == [1, 2]
    assert worker_counts(6) == [1, 2, 4, 6]
    assert worker_counts(8) == [1, 2, 4, 8]


def test_the_command_writes_its_figures_and_checks_its_options(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "closed-loop", "--mode", "noise", "--distance", "1", "--repeats", "1"]
    assert main([*argv, "--workers", "0", "--json", str(out)]) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith("bench closed-loop: late-straight")
    d = json.loads(out.read_text())
    assert [m["mode"] for m in d["modes"]] == ["noise"] and d["sweeps"] == []
    assert main([*argv, "--workers", "one,two"]) == 2
    assert "--workers takes worker counts" in capsys.readouterr().err
    assert main([*argv, "--repeats", "0", "--workers", "0"]) == 2


def test_the_model_mode_is_timed_at_each_thread_count_given(capsys) -> None:
    sc = scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 8.0}})
    r = bench_closed_loop(
        sc,
        distance_m=0.6,
        repeats=2,
        modes=("noise", "model"),
        workers=[],
        inference_threads=(2, 1),
    )
    assert [(m.mode, m.inference_threads) for m in r.modes] == [
        ("noise", None),
        ("model", 2),
        ("model", 1),
    ]
    # the same runs: only the threads differ
    assert r.modes[1].sim_s == r.modes[2].sim_s and len(r.modes[2].sim_s) == 2
    lines = r.lines()
    assert lines[2].startswith("model/2t") and lines[3].startswith("model/1t")
    assert "target ≥ 5x per core" in lines[3]
    with pytest.raises(ValueError, match="--inference-threads must be thread counts"):
        bench_closed_loop(sc, distance_m=0.6, repeats=1, workers=[], inference_threads=(0,))
    argv = ["bench", "closed-loop", "--mode", "noise", "--distance", "1", "--workers", "0"]
    assert main([*argv, "--inference-threads", "two"]) == 2
    assert "--inference-threads takes thread counts" in capsys.readouterr().err
