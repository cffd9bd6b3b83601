"""`cropfollow bench render`: renderer frames per second on one core, per scenario of a suite."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from cropfollow.camera import Camera
from sim.field import Field, generate_field
from sim.render import CameraWorldPose, FrameEffects, Renderer
from sim.scenario import Scenario

TARGET_FPS = 200.0  # DESIGN.md, "Targets": renderer ≥ 200 frames/s at 320x240 on one core


@dataclass(frozen=True)
class RenderBench:
    scenario: str
    fps_median: float
    fps_min: float
    fps_max: float
    frame_ms_p50: float
    frame_ms_p99: float

    def line(self) -> str:
        return (
            f"{self.scenario:22} {self.fps_median:6.0f} frames/s (min {self.fps_min:.0f}, max "
            f"{self.fps_max:.0f})  frame p50 {self.frame_ms_p50:.2f} ms, p99 {self.frame_ms_p99:.2f} ms"
        )


@dataclass(frozen=True)
class RenderSuiteBench:
    frames: int
    repeats: int
    scenarios: list[RenderBench]

    @property
    def slowest_fps(self) -> float:
        return min(b.fps_median for b in self.scenarios)

    @property
    def meets_target(self) -> bool:
        return self.slowest_fps >= TARGET_FPS

    def lines(self) -> list[str]:
        return [
            f"bench render: 320x240, one core, {self.frames} frames x {self.repeats} repeats per "
            f"scenario; target ≥ {TARGET_FPS:.0f} frames/s",
            *(b.line() for b in self.scenarios),
            f"slowest scenario median: {self.slowest_fps:.0f} frames/s "
            f"({'meets' if self.meets_target else 'MISSES'} the target)",
        ]


def driving_poses(field: Field, count: int, seed: int) -> list[CameraWorldPose]:
    """Poses a robot driving the lane sees: weaving ±0.2 m and ±25° along the row."""
    sc = field.scenario
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(count):
        s = 2.0 + (field.row_end_m - 20.0) * i / max(count - 1, 1)
        e = 0.2 * math.sin(0.7 * s) + rng.normal(0, 0.03)
        x, y, h = field.centre.at(s)
        poses.append(
            CameraWorldPose(
                float(x - e * math.sin(h)),
                float(y + e * math.cos(h)),
                sc.camera.height_m,
                float(h + math.radians(25.0) * math.cos(0.7 * s) + rng.normal(0, 0.02)),
                math.radians(sc.camera.pitch_deg + rng.normal(0, 1.0)),
                math.radians(rng.normal(0, 1.0)),
            )
        )
    return poses


def bench_render(
    scenario: Scenario, camera: Camera, frames: int = 100, repeats: int = 5, seed: int = 0
) -> RenderBench:
    cv2.setNumThreads(1)  # the target is per core
    field = generate_field(scenario)
    renderer = Renderer(field, camera)
    poses = driving_poses(field, frames, seed)
    effects = [
        FrameEffects(
            gain=1.0 + 0.05 * math.sin(i), blur_x_px=2.0 * (i % 3 == 0), noise_offset=(7 * i, 3 * i)
        )
        for i in range(frames)
    ]
    for p, e in zip(poses[:5], effects[:5], strict=True):
        renderer.render(p, e)
    fps, per_frame = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        for p, e in zip(poses, effects, strict=True):
            t0 = time.perf_counter()
            renderer.render(p, e)
            per_frame.append(time.perf_counter() - t0)
        fps.append(frames / (time.perf_counter() - start))
    ms = np.asarray(per_frame) * 1e3
    return RenderBench(
        scenario.name,
        float(np.median(fps)),
        float(np.min(fps)),
        float(np.max(fps)),
        float(np.percentile(ms, 50)),
        float(np.percentile(ms, 99)),
    )


def bench_render_suite(
    scenarios: list[Scenario], camera: Camera, frames: int = 200, repeats: int = 5
) -> RenderSuiteBench:
    if not scenarios:
        raise ValueError("bench render needs at least one scenario")
    return RenderSuiteBench(
        frames, repeats, [bench_render(sc, camera, frames, repeats) for sc in scenarios]
    )
