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


def test_the_field_classic_ratio_is_each_scenario_s_frame_time_ratio() -> None:
    from cropfollow_tools.bench.render import RenderBench, RenderSuiteBench

    def bench(name: str, look: str, fps: float) -> RenderBench:
        return RenderBench(name, fps, fps, fps, 1e3 / fps, 1e3 / fps, look)

    r = RenderSuiteBench(
        5,
        1,
        [
            bench("a", "classic", 300.0),
            bench("a", "field", 100.0),
            bench("b", "classic", 200.0),
            bench("b", "field", 160.0),
            bench("c", "classic", 250.0),  # measured in one look only: no ratio
        ],
    )
    assert r.ratios() == {"a": pytest.approx(3.0), "b": pytest.approx(1.25)}
    assert r.slowest("field") == 100.0 and r.slowest("classic") == 200.0
    assert r.looks == ["classic", "field"]
