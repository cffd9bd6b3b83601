"""`cropfollow bench lidar`: the LiDAR row fit against the truth, with and without a prior."""

from __future__ import annotations

import math

from cropfollow_tools.bench.lidar import bench_lidar
from sim.scenario import load_scenario


def test_bench_lidar_returns_both_modes() -> None:
    r = bench_lidar(load_scenario("late-straight"), count=4)
    assert r.scenario == "late-straight" and r.count == 4
    assert [f.with_prior for f in r.fits] == [False, True]
    for f in r.fits:
        assert 0 <= f.failures <= r.count and f.ms_median > 0.0
        if f.failures < r.count:  # some fit: its errors are real numbers, a few degrees at most
            assert math.isfinite(f.heading_l1_deg) and f.heading_l1_deg < 10.0
            assert math.isfinite(f.distance_ratio_l1) and f.distance_ratio_l1 < 0.2
    lines = r.lines()
    assert lines[1].startswith("without prior") and lines[2].startswith("with prior")
