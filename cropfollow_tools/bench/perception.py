"""Perception latency on this machine: preprocessing + network, FP32 against INT8."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from cropfollow.preprocess import InputSpec, prepare
from robot_agent.perception import make_session

TARGET_P50_MS = 20.0  # DESIGN.md: INT8, both outputs, ≤ 20 ms p50 per frame on 2 cores
FRAME_WIDTH, FRAME_HEIGHT = 320, 240  # the camera frames the robot gets


def bench_perception(export_dir: Path, frames: int = 200, threads: int = 2) -> list[str]:
    report = json.loads((export_dir / "export.json").read_text())
    spec = InputSpec.from_dict(report["input"])
    name = report["input_name"]
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (FRAME_HEIGHT, FRAME_WIDTH, 3), dtype=np.uint8)
    lines = [
        f"bench perception: {report['variant']} model, input {spec.width}x{spec.height} from "
        f"{FRAME_WIDTH}x{FRAME_HEIGHT} frames, {threads} onnxruntime thread(s), {frames} frames; "
        f"target INT8 p50 ≤ {TARGET_P50_MS:.0f} ms"
    ]
    medians = {}
    for precision in ("fp32", "int8"):
        sess = make_session((export_dir / f"model.{precision}.onnx").read_bytes(), threads)
        outputs = [o.name for o in sess.get_outputs()]
        for _ in range(10):
            sess.run(outputs, {name: prepare(frame, spec)})
        ms = []
        for _ in range(frames):
            t0 = time.perf_counter()
            sess.run(outputs, {name: prepare(frame, spec)})
            ms.append((time.perf_counter() - t0) * 1e3)
        v = np.asarray(ms)
        medians[precision] = float(np.median(v))
        lines.append(
            f"{precision}: p50 {np.median(v):.2f} ms, p95 {np.percentile(v, 95):.2f} ms "
            f"(min {v.min():.2f}, max {v.max():.2f})"
        )
    lines.append(
        f"INT8 / FP32 p50: {medians['int8'] / medians['fp32']:.2f}; INT8 p50 "
        f"{'meets' if medians['int8'] <= TARGET_P50_MS else 'MISSES'} the target"
    )
    return lines
