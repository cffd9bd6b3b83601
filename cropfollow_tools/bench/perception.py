"""`cropfollow bench perception`: perception latency on this machine, preprocessing +
network (+ the geometry that decodes a keypoint model's outputs), FP32 against INT8."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cropfollow.camera import Camera
from cropfollow.keypoints import KEYPOINT_OUTPUTS, KEYPOINT_SIGMA_OUTPUTS, CameraGeometry
from cropfollow.preprocess import InputSpec, prepare
from robot_agent.perception import make_session

TARGET_P50_MS = 20.0  # DESIGN.md: INT8, both outputs, ≤ 20 ms p50 per frame on 2 cores
FRAME_WIDTH, FRAME_HEIGHT = 320, 240  # the camera frames the robot gets
PRECISIONS = ("fp32", "int8")  # the two networks of an export folder


@dataclass(frozen=True)
class Latency:
    p50_ms: float
    p95_ms: float
    min_ms: float
    max_ms: float


@dataclass(frozen=True)
class PerceptionBench:
    variant: str
    input_width: int
    input_height: int
    threads: int
    frames: int
    latency: dict[str, Latency]  # precision ("fp32", "int8") → per-frame latency

    @property
    def int8_over_fp32(self) -> float:
        return self.latency["int8"].p50_ms / self.latency["fp32"].p50_ms

    @property
    def meets_target(self) -> bool:
        return self.latency["int8"].p50_ms <= TARGET_P50_MS

    def lines(self) -> list[str]:
        lines = [
            f"bench perception: {self.variant} model, input {self.input_width}x"
            f"{self.input_height} from {FRAME_WIDTH}x{FRAME_HEIGHT} frames, {self.threads} "
            f"onnxruntime thread(s), {self.frames} frames; target INT8 p50 ≤ {TARGET_P50_MS:.0f} ms"
        ]
        for precision, v in self.latency.items():
            lines.append(
                f"{precision}: p50 {v.p50_ms:.2f} ms, p95 {v.p95_ms:.2f} ms "
                f"(min {v.min_ms:.2f}, max {v.max_ms:.2f})"
            )
        lines.append(
            f"INT8 / FP32 p50: {self.int8_over_fp32:.2f}; INT8 p50 "
            f"{'meets' if self.meets_target else 'MISSES'} the target"
        )
        return lines


def bench_perception(export_dir: Path, frames: int = 200, threads: int = 2) -> PerceptionBench:
    report = json.loads((export_dir / "export.json").read_text())
    spec = InputSpec.from_dict(report["input"])
    name = report["input_name"]
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (FRAME_HEIGHT, FRAME_WIDTH, 3), dtype=np.uint8)
    family = report.get("family", "regression")
    # the default camera, 10° down: decoding's cost does not depend on the mount
    geometry = CameraGeometry(Camera.default(), 0.0, 10.0) if family == "keypoints" else None
    latency = {}
    for precision in PRECISIONS:
        sess = make_session((export_dir / f"model.{precision}.onnx").read_bytes(), threads)
        outputs = [o.name for o in sess.get_outputs()]

        def once(sess: object = sess, outputs: list[str] = outputs) -> None:
            run = sess.run(outputs, {name: prepare(frame, spec)})  # type: ignore[attr-defined]
            out = dict(zip(outputs, run, strict=True))
            if geometry is not None:  # a keypoint model's φ, d and σ are the robot's work too
                geometry.decode(
                    [float(out[n][0]) for n in KEYPOINT_OUTPUTS],
                    [float(out[n][0]) for n in KEYPOINT_SIGMA_OUTPUTS],
                    spec.width,
                    spec.height,
                )

        for _ in range(10):
            once()
        ms = []
        for _ in range(frames):
            t0 = time.perf_counter()
            once()
            ms.append((time.perf_counter() - t0) * 1e3)
        v = np.asarray(ms)
        latency[precision] = Latency(
            float(np.median(v)), float(np.percentile(v, 95)), float(v.min()), float(v.max())
        )
    variant = report["variant"] if family == "regression" else f"{family} ({report['variant']})"
    return PerceptionBench(variant, spec.width, spec.height, threads, frames, latency)
