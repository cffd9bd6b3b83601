"""`cropfollow bench render`: frames per second per scenario, and the command."""

from __future__ import annotations

import pytest

from cropfollow.camera import Camera
from cropfollow_tools.bench.render import TARGET_FPS, bench_render_suite
from cropfollow_tools.cli import main
from sim.scenario import load_scenario


def test_bench_render_returns_each_scenario_s_speed() -> None:
    scenarios = [load_scenario("early-straight"), load_scenario("late-curved")]
    r = bench_render_suite(scenarios, Camera.default(), frames=5, repeats=2)
    assert [b.scenario for b in r.scenarios] == ["early-straight", "late-curved"]
    for b in r.scenarios:
        assert 0.0 < b.fps_min <= b.fps_median <= b.fps_max
        assert 0.0 < b.frame_ms_p50 <= b.frame_ms_p99
    assert r.slowest_fps == min(b.fps_median for b in r.scenarios)
    assert r.meets_target == (r.slowest_fps >= TARGET_FPS)
    with pytest.raises(ValueError, match="at least one scenario"):
        bench_render_suite([], Camera.default())


def test_bench_render_command_prints_every_scenario_of_the_suite(capsys) -> None:
    assert main(["bench", "render", "--frames", "3", "--repeats", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("bench render: 320x240") and out[-1].startswith("slowest scenario")
    assert any(line.startswith("early-straight") for line in out[1:-1])
