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
from robot_agent.perception import load_networks, make_session

TARGET_P50_MS = 20.0  # DESIGN.md: INT8, both outputs, ≤ 20 ms p50 per frame on 2 cores
FRAME_WIDTH, FRAME_HEIGHT = 320, 240  # the camera frames the robot gets
PRECISIONS = ("fp32", "int8")  # the two networks of an export folder


@dataclass(frozen=True)
class Latency:
    p50_ms: float
    p95_ms: float
    min_ms: float
    max_ms: float

    @classmethod
    def of(cls, ms: list[float]) -> Latency:
        v = np.asarray(ms)
        return cls(float(np.median(v)), float(np.percentile(v, 95)), float(v.min()), float(v.max()))

    def line(self, label: str) -> str:
        return (
            f"{label}: p50 {self.p50_ms:.2f} ms, p95 {self.p95_ms:.2f} ms "
            f"(min {self.min_ms:.2f}, max {self.max_ms:.2f})"
        )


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
        lines += [v.line(precision) for precision, v in self.latency.items()]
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
        latency[precision] = Latency.of(ms)
    variant = report["variant"] if family == "regression" else f"{family} ({report['variant']})"
    return PerceptionBench(variant, spec.width, spec.height, threads, frames, latency)


@dataclass(frozen=True)
class PackageBench:
    """A package's networks as the robot runs them: the main network on every frame, and on
    a frame where it sees one row (canopy open) the one-row network after it on the same
    input (robot_agent.perception; docs/perception.md, "A one-row network beside the main
    one")."""

    version: str
    threads: int
    frames: int
    latency: dict[str, Latency]  # "main", and "main + one-row" where the package has one

    @property
    def one_row_over_main(self) -> float | None:
        both = self.latency.get("main + one-row")
        return None if both is None else both.p50_ms / self.latency["main"].p50_ms

    def lines(self) -> list[str]:
        lines = [
            f"bench perception: package {self.version}, {self.threads} onnxruntime thread(s), "
            f"{self.frames} frames each, alternating; preprocessing and the network(s), "
            f"without the row-visibility check; target p50 ≤ {TARGET_P50_MS:.0f} ms a frame"
        ]
        lines += [v.line(what) for what, v in self.latency.items()]
        ratio = self.one_row_over_main
        if ratio is not None:
            lines.append(f"a one-row frame / a two-row frame, p50: {ratio:.2f}")
        return lines


def bench_package(
    package_path: Path, trusted_keys: list[Path], frames: int = 200, threads: int = 2
) -> PackageBench:
    """Time a verified package's main network, and main then one-row network, per frame;
    the two are timed in alternation so that the machine's noise falls on both alike."""
    from cropfollow.modelpack import load_public_key, open_package

    package = open_package(package_path, [load_public_key(k) for k in trusted_keys])
    m = package.manifest
    if m.family != "regression":
        raise ValueError(f"{m.version} is a {m.family} package; time its export with --export")
    spec = InputSpec.from_dict(m.input)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (FRAME_HEIGHT, FRAME_WIDTH, 3), dtype=np.uint8)
    sessions = [s for s in load_networks(package, threads) if s is not None]
    one_row = len(sessions) == 2
    names = [[o.name for o in s.get_outputs()] for s in sessions]

    def once(n: int) -> float:
        t0 = time.perf_counter()
        x = prepare(frame, spec)
        for sess, outputs in zip(sessions[:n], names[:n], strict=True):
            sess.run(outputs, {m.input_name: x})
        return (time.perf_counter() - t0) * 1e3

    cases = {"main": 1} | ({"main + one-row": 2} if one_row else {})
    for _ in range(10):
        for n in cases.values():
            once(n)
    ms: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(frames):
        for what, n in cases.items():
            ms[what].append(once(n))
    latency = {what: Latency.of(values) for what, values in ms.items()}
    return PackageBench(m.version, threads, frames, latency)
