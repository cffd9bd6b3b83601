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
