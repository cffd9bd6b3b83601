"""Sensor models: gyro, wheel encoders, a 2D LiDAR, and the camera's frame-to-frame effects.

- Gyro: true yaw rate + bias (random walk) + white noise.
- Inclinometer: the IMU's roll and pitch of the body (what an accelerometer's gravity vector
  gives a fused IMU): the terrain's attitude under the robot + white noise.
- Encoders: the wheels' surface speeds (which over-read the body's motion when it slips or
  skids) + white noise.
- LiDAR: a Hokuyo UST-10LX-like planar scanner (270° field, 0.25° steps, 40 Hz, 10 m) at a
  fixed height. Its beams hit stalks (circles) that reach the scan plane and leaves whose
  spines cross it; early-season plants below the plane give it nothing.
- Camera effects: exposure wander, motion blur from the yaw rate and bumps, and leaves that
  brush over the lens now and then.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.field import Field
from sim.render import FrameEffects, LensLeaf
from sim.scenario import Scenario

LIDAR_FOV_RAD = math.radians(270.0)  # Hokuyo UST-10LX data sheet: 270° field of view
LIDAR_STEP_RAD = math.radians(0.25)  # UST-10LX data sheet: 0.25° angular resolution
LIDAR_RATE_HZ = 40.0  # UST-10LX data sheet: 25 ms scan
LIDAR_RANGE_M = 10.0  # UST-10LX
LIDAR_LEAF_RADIUS_FRACTION = 0.5  # a leaf crossing the plane shows as a circle of half its width
EXPOSURE_S = 1.0 / 30.0  # shutter time for motion blur (30 fps camera)


@dataclass
class Gyro:
    noise_radps: float
    bias_walk_radps: float
    rng: np.random.Generator
    bias_radps: float = 0.0

    def measure(self, true_yaw_rate_radps: float, dt_s: float) -> float:
        self.bias_radps += (
            self.bias_walk_radps * math.sqrt(max(dt_s, 0.0)) * self.rng.standard_normal()
        )
        return true_yaw_rate_radps + self.bias_radps + self.noise_radps * self.rng.standard_normal()


@dataclass
class Inclinometer:
    noise_deg: float
    rng: np.random.Generator

    def measure(self, roll_rad: float, pitch_rad: float) -> tuple[float, float]:
        """(roll, pitch) in degrees, the renderer's and the labels' signs (pitch down +)."""
        a, b = self.rng.standard_normal(2).tolist()  # Python floats: cheaper than indexing
        return math.degrees(roll_rad) + self.noise_deg * a, math.degrees(
            pitch_rad
        ) + self.noise_deg * b


@dataclass
class Encoders:
    noise_mps: float
    rng: np.random.Generator

    def measure(self, left_mps: float, right_mps: float) -> tuple[float, float]:
        a, b = self.rng.standard_normal(2).tolist()  # Python floats: cheaper than indexing
        return left_mps + self.noise_mps * a, right_mps + self.noise_mps * b


def lidar_angles() -> NDArray[np.float64]:
    count = round(LIDAR_FOV_RAD / LIDAR_STEP_RAD) + 1
    return -0.5 * LIDAR_FOV_RAD + LIDAR_STEP_RAD * np.arange(count)


@dataclass(frozen=True)
class LidarObstacles:
    """Circles where plants cut the scan plane, sorted by the arc length s of their plant."""

    centres: NDArray[np.float64]  # (N, 2) world
    radii: NDArray[np.float64]  # (N,)
    s: NDArray[np.float64]  # (N,)

    def near(self, s_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        lo, hi = np.searchsorted(self.s, [s_m - LIDAR_RANGE_M, s_m + LIDAR_RANGE_M])
        return self.centres[lo:hi], self.radii[lo:hi]


def lidar_obstacles(field: Field, height_m: float) -> LidarObstacles:
    """Every stalk that reaches the scan plane, and every leaf spine that crosses it."""
    tall = field.stalk_height_m >= height_m
    centres = [field.stalk_xy[tall]]
    radii = [field.stalk_radius_m[tall]]
    s_all = [field.stalk_s[tall]]
    prim = field.primitives
    leaves = ~prim.straight
    pts = prim.points[leaves].astype(np.float64)
    if len(pts):
        z = pts[:, :, 2] - height_m
        crossing = np.signbit(z[:, :-1]) != np.signbit(z[:, 1:])
        i, j = np.nonzero(crossing)
        if len(i):
            p, q = pts[i, j], pts[i, j + 1]
            t = (height_m - p[:, 2]) / (q[:, 2] - p[:, 2])
            centres.append(p[:, :2] + t[:, None] * (q[:, :2] - p[:, :2]))
            radii.append(LIDAR_LEAF_RADIUS_FRACTION * prim.width_m[leaves][i].astype(np.float64))
            s_all.append(prim.s[leaves][i])
    s_cat = np.concatenate(s_all)
    order = np.argsort(s_cat, kind="stable")
    return LidarObstacles(
        np.concatenate(centres)[order], np.concatenate(radii)[order], s_cat[order]
    )


def lidar_scan(
    origin_xy: tuple[float, float],
    yaw_rad: float,
    centres: NDArray[np.float64],
    radii: NDArray[np.float64],
    noise_m: float,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Ranges (inf for no return) of every beam from ``origin_xy`` facing ``yaw_rad``."""
    angles = lidar_angles()
    count = len(angles)
    ranges = np.full(count, np.inf)
    if len(centres) == 0:
        return ranges
    d = centres - np.asarray(origin_xy)
    dist = np.hypot(d[:, 0], d[:, 1])
    keep = (dist < LIDAR_RANGE_M + radii) & (
        dist > radii
    )  # the scanner inside a circle sees nothing of it
    d, r, dist = d[keep], radii[keep], dist[keep]
    if len(d) == 0:
        return ranges
    # Each circle covers the beams within asin(r / dist) of its bearing: test only those.
    bearing = np.arctan2(d[:, 1], d[:, 0]) - yaw_rad
    bearing = np.arctan2(np.sin(bearing), np.cos(bearing))
    half = np.arcsin(np.minimum(r / dist, 1.0))
    lo = np.ceil((bearing - half - angles[0]) / LIDAR_STEP_RAD).astype(np.int64)
    hi = np.floor((bearing + half - angles[0]) / LIDAR_STEP_RAD).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)
    owner = np.repeat(np.arange(len(d)), n)
    first = np.repeat(np.cumsum(n) - n, n)
    beam = lo[owner] + (np.arange(len(owner)) - first)
    inside = (beam >= 0) & (beam < count)
    owner, beam = owner[inside], beam[inside]
    a = yaw_rad + angles[beam]
    along = np.cos(a) * d[owner, 0] + np.sin(a) * d[owner, 1]
    disc = r[owner] ** 2 - (dist[owner] ** 2 - along**2)
    ok = (disc >= 0) & (along > 0)
    t = along[ok] - np.sqrt(disc[ok])
    np.minimum.at(ranges, beam[ok], t)
    hit = np.isfinite(ranges) & (ranges <= LIDAR_RANGE_M)
    ranges[~hit] = np.inf
    ranges[hit] += noise_m * rng.standard_normal(int(hit.sum()))
    return ranges


@dataclass
class CameraEffects:
    """Makes each frame's FrameEffects from the motion and the scenario's camera settings."""

    scenario: Scenario
    fx_px: float
    fy_px: float
    rng: np.random.Generator
    _exposure: float = 0.0
    _leaf_until_s: float = -1.0
    _leaf_start_s: float = 0.0
    _leaf: LensLeaf | None = None
    _leaf_sweep: float = 0.0

    def next(
        self, t_s: float, dt_s: float, yaw_rate_radps: float, pitch_rate_radps: float
    ) -> FrameEffects:
        cam = self.scenario.camera
        a = math.exp(-dt_s / 2.0)
        self._exposure = a * self._exposure + math.sqrt(1 - a * a) * self.rng.standard_normal()
        gain = float(
            np.clip(1.0 + self.scenario.lighting.exposure_jitter * self._exposure, 0.4, 1.8)
        )
        blur_x = cam.motion_blur * abs(yaw_rate_radps) * self.fx_px * EXPOSURE_S
        blur_y = cam.motion_blur * abs(pitch_rate_radps) * self.fy_px * EXPOSURE_S
        leaf = None
        if cam.leaf_over_lens_per_min > 0:
            if (
                t_s > self._leaf_until_s
                and self.rng.random() < cam.leaf_over_lens_per_min / 60.0 * dt_s
            ):
                self._leaf_start_s = t_s
                self._leaf_until_s = t_s + float(self.rng.uniform(0.3, 1.2))
                self._leaf = LensLeaf(
                    cx=float(self.rng.uniform(0.0, 1.0)),
                    cy=float(self.rng.uniform(-0.1, 0.6)),
                    angle_deg=float(self.rng.uniform(-60, 60)),
                    length=float(self.rng.uniform(0.6, 1.4)),
                    width=float(self.rng.uniform(0.15, 0.45)),
                    opacity=float(self.rng.uniform(0.75, 0.98)),
                )
                self._leaf_sweep = float(self.rng.uniform(-0.6, 0.6))
            if t_s <= self._leaf_until_s and self._leaf is not None:
                k = (t_s - self._leaf_start_s) / max(self._leaf_until_s - self._leaf_start_s, 1e-6)
                base = self._leaf
                leaf = LensLeaf(
                    base.cx + self._leaf_sweep * k,
                    base.cy,
                    base.angle_deg,
                    base.length,
                    base.width,
                    base.opacity,
                )
        return FrameEffects(
            gain=gain,
            blur_x_px=blur_x,
            blur_y_px=blur_y,
            noise_offset=(int(self.rng.integers(0, 1 << 16)), int(self.rng.integers(0, 1 << 16))),
            lens_leaf=leaf,
        )
