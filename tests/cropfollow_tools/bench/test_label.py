"""`cropfollow bench label`: time per annotation."""

from __future__ import annotations

import pytest

from cropfollow_tools.bench.label import bench_label
from cropfollow_tools.cli import main


def test_bench_label_returns_time_per_annotation() -> None:
    r = bench_label(count=20, repeats=3)
    assert r.count == 20 and r.repeats == 3
    assert 0.0 < r.us_min <= r.us_median <= r.us_max
    assert r.per_second == pytest.approx(1e6 / r.us_median)
    with pytest.raises(ValueError, match="--count and --repeats"):
        bench_label(count=0)


def test_bench_label_command(capsys) -> None:
    assert main(["bench", "label", "--count", "10", "--repeats", "1"]) == 0
    assert "annotations/s on one core" in capsys.readouterr().out
