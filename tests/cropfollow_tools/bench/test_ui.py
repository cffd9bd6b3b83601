"""`cropfollow bench ui`'s arithmetic (the browser run itself is `make bench`'s)."""

from __future__ import annotations

import pytest

from cropfollow_tools.bench.ui import (
    HOPS,
    UiBench,
    UiRepeat,
    _pair_status,
    _percentiles,
    bench_ui,
    robot_groups,
)


def test_a_shown_status_pairs_with_its_latest_send_before_it() -> None:
    sent = [(10, 1000.0), (11, 1500.0), (10, 46000.0)]  # 10 again a cycle later
    shown = [(11, 1540.0), (10, 46080.0), (12, 47000.0)]  # 12 was never sent: no pair
    assert _pair_status(sent, shown) == pytest.approx([40.0, 80.0])


def _repeat(p99: float, lost: int = 0) -> UiRepeat:
    stats = {"p50": p99 / 2, "p95": p99 * 0.9, "p99": p99, "max": p99, "n": 30}
    hops = {hop: stats for hop in HOPS}
    return UiRepeat(stats, stats, hops, stats, stats, 0.0, lost, 0)


def test_the_target_holds_only_when_every_repeat_meets_it() -> None:
    ok = UiBench(100, 20, 6000.0, 30, 20.0, [_repeat(120.0), _repeat(240.0)])
    assert ok.spread("tap_to_handler_ms", "p99") == (180.0, 120.0, 240.0)
    assert ok.lines()[-1].endswith(": met")
    slow = UiBench(100, 20, 6000.0, 30, 20.0, [_repeat(120.0), _repeat(260.0)])
    assert slow.lines()[-1].endswith(": NOT met")
    lost = UiBench(100, 20, 6000.0, 30, 20.0, [_repeat(120.0, lost=1)])
    assert "NOT met (1 taps never reached the robot)" in lost.lines()[-1]


def test_percentiles_of_nothing_are_none() -> None:
    assert _percentiles([])["p99"] is None
    assert _percentiles([5.0, 7.0])["max"] == 7.0


def test_the_measured_robot_has_a_process_of_its_own_and_the_load_is_shared_out() -> None:
    ids = [(i, f"key-{i}") for i in range(1, 21)]
    measured, others = robot_groups(ids, loaded=5, rate=400.0)
    assert measured.robots == ids[:1] and measured.handler and measured.producing == 1
    assert others.robots == ids[1:] and not others.handler and others.producing == 4
    assert measured.rate_each == others.rate_each == 80.0  # 400 msg/s over 5 robots
    assert others.watched == 20 and measured.watched is None


def test_a_fleet_of_one_is_refused_with_what_to_give() -> None:
    with pytest.raises(ValueError, match="--robots 2 or more"):
        bench_ui(robots=1, loaded=1)
    with pytest.raises(ValueError, match="must be positive"):
        bench_ui(robots=4, loaded=2, taps=0)
