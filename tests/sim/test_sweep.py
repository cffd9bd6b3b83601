"""A sweep's runs on local processes give the serial run's metrics, in the specs' order; bad
placements and failing runs say what is wrong."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from sim.closed_loop import LoopResult, LoopSpec
from sim.scenario import scenario_from_dict
from sim.sweep import SweepPlan, local_cores, run_sweep, simulated_metrics


def simulated(metrics: dict) -> str:
    """The simulated metrics as JSON text, where a NaN equals itself."""
    return json.dumps(simulated_metrics(metrics), sort_keys=True)


def small_specs() -> list[LoopSpec]:
    a = scenario_from_dict({"base": "late-straight", "name": "a", "rows": {"row_length_m": 8.0}})
    b = scenario_from_dict({"base": "early-straight", "name": "b", "rows": {"row_length_m": 8.0}})
    return [
        LoopSpec(a, distance_m=4.0, seed=0),
        LoopSpec(b, system="oracle", distance_m=4.0, seed=1),
        LoopSpec(a, system="lidar", use_imu=False, distance_m=4.0, seed=2),
    ]


def test_two_workers_give_the_serial_metrics_in_the_specs_order() -> None:
    specs = small_specs()
    serial_seen: list[int] = []
    serial = run_sweep(specs, workers=1, on_result=lambda i, r: serial_seen.append(i))
    assert serial_seen == [0, 1, 2]  # in this process, one after the other
    seen: dict[int, LoopResult] = {}
    parallel = run_sweep(specs, workers=2, on_result=lambda i, r: seen.__setitem__(i, r))
    assert sorted(seen) == [0, 1, 2]
    assert [simulated(m) for m in parallel] == [simulated(m) for m in serial]
    assert [m["seed"] for m in parallel] == [0, 1, 2]  # the specs' order, not the finishing
    # the whole result comes back, with its trace for plots
    assert seen[1].spec == specs[1] and seen[1].trace["offset_m"]
    assert seen[1].metrics == parallel[1]
    # the seeds matter: another seed is another field, so equality is not a constant
    assert (
        serial[0]["field_seeds"]
        != run_sweep([LoopSpec(specs[0].scenario, distance_m=1.0, seed=5)], workers=1)[0][
            "field_seeds"
        ]
    )


def test_worker_counts_are_checked() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        run_sweep(small_specs(), workers=0)
    with pytest.raises(ValueError, match="not both"):
        run_sweep(small_specs(), workers=2, ray_address="auto")
    with pytest.raises(ValueError, match="address is empty"):
        SweepPlan(ray_address=" ")
    assert run_sweep([], workers=3) == []
    assert SweepPlan(workers=8).local_workers(3) == 3  # never more processes than runs
    assert SweepPlan().local_workers(1000) == local_cores() >= 1


def test_a_failing_run_raises_its_own_error_naming_the_run(tmp_path: Path) -> None:
    specs = small_specs()
    bad = LoopSpec(specs[0].scenario, distance_m=4.0, seed=3, metrics_path=tmp_path / "none.json")
    with pytest.raises(ValueError, match="error model's metrics") as info:
        run_sweep([specs[1], bad], workers=2)
    assert any("sweep run 1: a / cropfollow / seed 3" in n for n in info.value.__notes__)


def test_ray_that_is_not_installed_says_how_to_install_it(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    with pytest.raises(ValueError, match=r"pip install 'cropfollow\[ray\]'"):
        run_sweep(small_specs(), ray_address="auto")


def test_a_ray_address_nobody_answers_at_fails_at_once() -> None:
    import ray

    assert not ray.is_initialized()
    with pytest.raises(ValueError, match=r"no Ray cluster answers at 127\.0\.0\.1:1"):
        run_sweep(small_specs(), ray_address="127.0.0.1:1")  # port 1: refused
    with pytest.raises(ValueError, match=r"no Ray cluster answers at ray://127\.0\.0\.1:1"):
        run_sweep(small_specs(), ray_address="ray://127.0.0.1:1")
    with pytest.raises(ValueError, match="is not host:port"):
        run_sweep(small_specs(), ray_address="somewhere")
    assert not ray.is_initialized()


def test_workers_run_the_network_on_one_thread_with_the_same_answers() -> None:
    sc = scenario_from_dict({"base": "late-gaps", "rows": {"row_length_m": 8.0}})
    specs = [LoopSpec(sc, perception="model", distance_m=1.0, seed=s) for s in (0, 1)]
    serial: list[LoopResult] = []
    run_sweep(specs, workers=1, on_result=lambda i, r: serial.append(r))
    assert [r.spec.inference_threads for r in serial] == [None, None]  # the robot's two
    parallel: dict[int, LoopResult] = {}
    run_sweep(specs, workers=2, on_result=lambda i, r: parallel.__setitem__(i, r))
    assert [parallel[i].spec.inference_threads for i in (0, 1)] == [1, 1]  # a worker is a core
    for i in (0, 1):
        assert simulated(parallel[i].metrics) == simulated(serial[i].metrics)
        assert parallel[i].trace["offset_m"] == serial[i].trace["offset_m"]
    with pytest.raises(ValueError, match="inference threads must be at least 1"):
        LoopSpec(sc, perception="model", inference_threads=0)
