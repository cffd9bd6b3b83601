"""`cropfollow bench perception`: FP32 and INT8 latency of an export folder's networks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cropfollow.preprocess import InputSpec
from cropfollow_tools.bench.perception import TARGET_P50_MS, bench_perception
from tests.fleet import tiny_network


def _export(tmp_path: Path) -> Path:
    """An export folder as `cropfollow model export` writes it, with a tiny real network."""
    net = tiny_network(32, 24)
    for precision in ("fp32", "int8"):
        (tmp_path / f"model.{precision}.onnx").write_bytes(net)
    report = {"input": InputSpec(32, 24).to_dict(), "input_name": "image", "variant": "combined"}
    (tmp_path / "export.json").write_text(json.dumps(report))
    return tmp_path


def test_bench_perception_times_both_networks(tmp_path: Path) -> None:
    r = bench_perception(_export(tmp_path), frames=5, threads=1)
    assert set(r.latency) == {"fp32", "int8"} and (r.input_width, r.input_height) == (32, 24)
    for v in r.latency.values():
        assert 0.0 < v.min_ms <= v.p50_ms <= v.p95_ms <= v.max_ms
    assert r.int8_over_fp32 == pytest.approx(r.latency["int8"].p50_ms / r.latency["fp32"].p50_ms)
    assert r.meets_target == (r.latency["int8"].p50_ms <= TARGET_P50_MS)


def test_bench_package_times_the_main_network_and_both_where_it_has_a_one_row_one(
    tmp_path: Path,
) -> None:
    from cropfollow_tools.bench.perception import bench_package
    from tests.fleet import package_bytes
    from tests.robot_agent.test_one_row_network import two_network_package
    from tests.robot_agent.updater.ota_fixtures import keypair

    keys = keypair(tmp_path)
    two, plain = tmp_path / "two.cfpkg", tmp_path / "plain.cfpkg"
    two.write_bytes(two_network_package(keys.private))
    plain.write_bytes(package_bytes(keys.private, "p-1"))
    r = bench_package(two, [keys.public], frames=5, threads=1)
    assert set(r.latency) == {"main", "main + one-row"} and r.version == "t-1"
    for v in r.latency.values():
        assert 0.0 < v.min_ms <= v.p50_ms <= v.p95_ms <= v.max_ms
    ratio = r.one_row_over_main
    assert ratio is not None
    assert ratio == pytest.approx(r.latency["main + one-row"].p50_ms / r.latency["main"].p50_ms)
    assert any("a one-row frame / a two-row frame" in line for line in r.lines())
    alone = bench_package(plain, [keys.public], frames=5, threads=1)
    assert set(alone.latency) == {"main"} and alone.one_row_over_main is None
