"""The ingest benchmark's own checks, on a small load: two server processes (one killed
mid-stream), nothing lost or doubled, and the counts come from the database file."""

from __future__ import annotations

import json

import pytest

from cropfollow_tools.bench.ingest import bench_ingest


@pytest.mark.slow  # three server processes start: ~10 s on an idle machine
def test_small_ingest_run_with_a_server_kill_loses_nothing() -> None:
    result = bench_ingest(robots=2, rate=200.0, seconds=2.0, restart=True)
    assert result.restart is not None and set(result.runs) == {"steady", "restart"}
    for run in result.runs.values():
        assert run.lost == 0 and run.duplicates == 0 and run.exactly_once
        assert run.sent == run.stored >= 2 * 200 * 0.8  # ~400 telemetry + 2 status
        assert run.latency_ms_p50 <= run.latency_ms_p95 <= run.latency_ms_p99
        assert run.acked_per_s_min <= run.acked_per_s_median <= run.acked_per_s_max
    assert result.steady.restart_s is None and not result.steady.restart
    assert result.restart.restart_s is not None and result.restart.restart_s > 0
    assert result.restart.reconnects >= 2  # both robots came back after the kill
    assert result.exactly_once
    written = json.loads(json.dumps(result.to_json()))  # what --json writes: plain JSON
    assert written["restart"]["stored"] == result.restart.stored


def test_ingest_refuses_an_empty_load() -> None:
    with pytest.raises(ValueError, match="--robots must be at least 1"):
        bench_ingest(robots=0)
