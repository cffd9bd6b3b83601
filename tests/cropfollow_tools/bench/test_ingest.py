"""The ingest benchmark's own checks, on a small load: two server processes (one killed
mid-stream), nothing lost or doubled, and the counts come from the database file."""

from __future__ import annotations

import pytest

from robot_agent.link_bench import bench_ingest


@pytest.mark.slow  # three server processes start: ~10 s on an idle machine
def test_small_ingest_run_with_a_server_kill_loses_nothing() -> None:
    lines, out = bench_ingest(robots=2, rate=200.0, seconds=2.0, restart=True)
    for run in ("steady", "restart"):
        r = out[run]
        assert r["lost"] == 0 and r["duplicates"] == 0
        assert r["sent"] == r["stored"] >= 2 * 200 * 0.8  # ~400 telemetry + 2 status
    assert out["restart"]["reconnects"] >= 2  # both robots came back after the kill
    assert any("killed and restarted" in line for line in lines)
