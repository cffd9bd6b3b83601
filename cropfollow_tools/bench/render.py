"""`cropfollow bench render`: renderer frames per second on one core, per scenario of a suite
and per renderer look (classic, field), with each frame's texture (Laplacian std)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np

from cropfollow.camera import Camera
from sim.field import Field, generate_field
from sim.render import CameraWorldPose, FrameEffects, Renderer
from sim.render_field import laplacian_std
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
    look: str = "classic"
    # median std of the Laplacian of the grey frames (sim.render_field.laplacian_std)
    texture: float = 0.0

    def line(self) -> str:
        return (
            f"{self.scenario:22} {self.look:8} {self.fps_median:6.0f} frames/s (min "
            f"{self.fps_min:.0f}, max {self.fps_max:.0f})  frame p50 {self.frame_ms_p50:.2f} ms, "
            f"p99 {self.frame_ms_p99:.2f} ms  texture {self.texture:.1f}"
        )


@dataclass(frozen=True)
class RenderSuiteBench:
    frames: int
    repeats: int
    scenarios: list[RenderBench]

    @property
    def looks(self) -> list[str]:
        return list(dict.fromkeys(b.look for b in self.scenarios))

    def slowest(self, look: str | None = None) -> float:
        """The slowest scenario's median frames/s, of one look or of all."""
        return min(b.fps_median for b in self.scenarios if look is None or b.look == look)

    def ratios(self, look: str = "field", base: str = "classic") -> dict[str, float]:
        """Per scenario measured in both looks: how many times ``base``'s median frames/s
        ``look``'s is slower by (its frame time over base's). Steadier than frames/s on a
        loaded machine: both looks run one after the other under the same load."""
        fps = {(b.scenario, b.look): b.fps_median for b in self.scenarios}
        return {
            name: fps[(name, base)] / fps[(name, look)]
            for name in dict.fromkeys(b.scenario for b in self.scenarios)
            if (name, look) in fps and (name, base) in fps
        }

    @property
    def slowest_fps(self) -> float:
        return self.slowest()

    @property
    def meets_target(self) -> bool:
        return self.slowest_fps >= TARGET_FPS

    def lines(self) -> list[str]:
        out = [
            f"bench render: 320x240, one core, {self.frames} frames x {self.repeats} repeats per "
            f"scenario and look; target ≥ {TARGET_FPS:.0f} frames/s; texture = median std of "
            "the grey frame's Laplacian",
            *(b.line() for b in self.scenarios),
        ]
        ratios = self.ratios()
        if ratios:
            out.append(
                "field/classic frame time: "
                + ", ".join(f"{name} {r:.2f}" for name, r in ratios.items())
                + f" (median {float(np.median(list(ratios.values()))):.2f})"
            )
        for look in self.looks:
            fps = self.slowest(look)
            texture = float(np.median([b.texture for b in self.scenarios if b.look == look]))
            out.append(
                f"slowest scenario median ({look}): {fps:.0f} frames/s "
                f"({'meets' if fps >= TARGET_FPS else 'MISSES'} the target); median texture "
                f"{texture:.1f}"
            )
        return out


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
    scenario: Scenario,
    camera: Camera,
    frames: int = 100,
    repeats: int = 5,
    seed: int = 0,
    look: str | None = None,
) -> RenderBench:
    """Frames/s of one scenario in one look (None: the scenario's own ``render.look``)."""
    cv2.setNumThreads(1)  # the target is per core
    if look is not None:
        scenario = replace(scenario, render=replace(scenario.render, look=look))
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
    fps, per_frame, texture = [], [], []
    for rep in range(repeats):
        start = time.perf_counter()
        for p, e in zip(poses, effects, strict=True):
            t0 = time.perf_counter()
            frame = renderer.render(p, e)
            per_frame.append(time.perf_counter() - t0)
            if rep == 0:
                texture.append(frame)
        fps.append(frames / (time.perf_counter() - start))
    ms = np.asarray(per_frame) * 1e3
    return RenderBench(
        scenario.name,
        float(np.median(fps)),
        float(np.min(fps)),
        float(np.max(fps)),
        float(np.percentile(ms, 50)),
        float(np.percentile(ms, 99)),
        scenario.render.look,
        float(np.median([laplacian_std(f) for f in texture])),
    )


def bench_render_suite(
    scenarios: list[Scenario],
    camera: Camera,
    frames: int = 200,
    repeats: int = 5,
    looks: tuple[str | None, ...] = (None,),
) -> RenderSuiteBench:
    """Each scenario in each look (None: the scenario's own), one after the other, so that
    the looks are measured on the same poses and the same machine load."""
    if not scenarios:
        raise ValueError("bench render needs at least one scenario")
    if not looks:
        raise ValueError("bench render needs at least one look")
    return RenderSuiteBench(
        frames,
        repeats,
        [
            bench_render(sc, camera, frames, repeats, look=look)
            for sc in scenarios
            for look in looks
        ],
    )
