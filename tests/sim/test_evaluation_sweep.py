"""The evaluation's report is the same on one process, on two and on a local Ray instance:
every run is determined by its spec."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.evaluation import EvalConfig, run_eval
from sim.scenario import scenario_from_dict


def small_eval(**placement) -> EvalConfig:  # type: ignore[no-untyped-def]
    scenarios = (
        scenario_from_dict({"base": "late-straight", "name": "a", "rows": {"row_length_m": 8.0}}),
        scenario_from_dict({"base": "early-straight", "name": "b", "rows": {"row_length_m": 8.0}}),
    )
    # the gap study drives all three systems on both scenarios: 6 runs of 6 m
    return EvalConfig(scenarios, seeds=(0,), distance_m=6.0, studies=("gaps",), **placement)


def report_files(report: Path) -> dict[str, bytes]:
    return {str(p.relative_to(report)): p.read_bytes() for p in report.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> tuple[dict, dict[str, bytes]]:  # type: ignore[no-untyped-def]
    report = tmp_path_factory.mktemp("serial")
    lines: list[str] = []
    metrics = run_eval(small_eval(workers=1), report, lines.append)
    assert len(lines) == 6 and lines[0].startswith("[1/6] gaps ")
    return metrics, report_files(report)


def check_same(serial: tuple[dict, dict[str, bytes]], metrics: dict, report: Path) -> None:
    want_metrics, want_files = serial
    # as JSON text: a NaN (no RMSE of a run that could not drive) equals itself there
    assert json.dumps(metrics, sort_keys=True) == json.dumps(want_metrics, sort_keys=True)
    files = report_files(report)
    # metrics.json, report.md and each cell's trajectory plot, byte for byte
    assert sorted(files) == sorted(want_files)
    assert len([f for f in files if f.startswith("trajectories/")]) == 6
    assert files == want_files
    cells = json.loads(files["metrics.json"])["tables"]["gaps"]
    assert [(c["scenario"], c["system"]) for c in cells] == [
        (s, system) for s in ("a", "b") for system in ("lidar", "cropfollow", "oracle")
    ]


def test_two_workers_write_the_serial_report(serial, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    lines: list[str] = []
    metrics = run_eval(small_eval(workers=2), tmp_path, lines.append)
    check_same(serial, metrics, tmp_path)
    assert sorted(int(line[1]) for line in lines) == [1, 2, 3, 4, 5, 6]


def test_a_local_ray_instance_writes_the_serial_report(serial, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import ray

    metrics = run_eval(small_eval(ray_address="local"), tmp_path)
    check_same(serial, metrics, tmp_path)
    assert not ray.is_initialized()  # the sweep stopped the instance it started


def test_the_placement_is_checked_before_any_run(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least 1"):
        run_eval(small_eval(workers=0), tmp_path / "r")
    assert not (tmp_path / "r").exists()
