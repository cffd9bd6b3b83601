"""`cropfollow bench agent`: the agent in real-time mode on the simulator's wall clock."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cropfollow_tools.bench.agent import bench_agent, latency_summary
from sim.scenario import load_scenario


def _metrics(tmp_path: Path) -> Path:
    """A small metrics.json in the shape `cropfollow evaluate` writes (noise perception)."""
    path = tmp_path / "metrics.json"
    sigma_h, sigma_d = 3.0, 0.04
    path.write_text(
        json.dumps(
            {
                "model_l1": {
                    "heading_deg": {"median": sigma_h * 0.6745, "p95": sigma_h * 2.2},
                    "distance_ratio": {"median": sigma_d * 0.6745, "p95": sigma_d * 2.2},
                }
            }
        )
    )
    return path


def test_bench_agent_returns_the_run_and_its_latencies(tmp_path: Path) -> None:
    metrics = _metrics(tmp_path)
    r = bench_agent(load_scenario("late-straight"), 1.0, "noise", Path("-"), [], metrics)
    assert r.scenario == "late-straight" and r.perception == "noise" and r.seconds == 1.0
    assert r.control_ms and all(ms > 0.0 for ms in r.control_ms)  # the loop ran
    assert r.distance_m >= 0.0 and r.interventions >= 0 and r.physics_overruns >= 0
    if r.command_latency_ms:  # whether a frame reached the motors in 1 s depends on load
        p99 = r.command_p99_ms
        assert p99 is not None
        assert min(r.command_latency_ms) <= p99 <= max(r.command_latency_ms)
    else:
        assert r.command_p99_ms is None
    assert r.lines()[1].startswith(latency_summary(r.command_latency_ms))
    with pytest.raises(ValueError, match="--seconds must be positive"):
        bench_agent(load_scenario("late-straight"), 0.0, "noise", Path("-"), [], metrics)


def test_the_command_runs_from_its_arguments(tmp_path: Path, capsys) -> None:
    from cropfollow_tools.cli import main

    argv = ["bench", "agent", "--seconds", "0.5", "--perception", "noise"]
    assert main([*argv, "--metrics", str(_metrics(tmp_path))]) == 0
    assert "control step:" in capsys.readouterr().out
