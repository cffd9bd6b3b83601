"""A skid-steer body (TerraSentia's size by default), with actuator lag, limits and slip.

Its size is the scenario's (``[robot] track_m``, ``body_width_m``, ``body_length_m``): the
track sets how wheel speeds differ in a turn, the footprint what touches a stalk.

State: pose (x, y, yaw) in the world, and the actuated forward speed v and yaw rate ω. The
drive follows commanded (v, ω) through first-order lags with acceleration and speed limits.
Skid steering loses part of the commanded turn (``yaw_slip``) and wheels slip forwards
(``speed_slip``), so wheel odometry over-reads both; a slowly varying disturbance (ruts,
stalks brushing the wheels) adds yaw rate and sideways drift.

    ẋ = v_t cos ψ − u_t sin ψ      ẏ = v_t sin ψ + u_t cos ψ      ψ̇ = ω_t
    v_t = v (1 − speed_slip)       ω_t = ω (1 − yaw_slip) + w_ω    u_t = w_u − |v_t| sin θ / C

with w_ω, w_u Ornstein–Uhlenbeck disturbances, and θ the side slope (left side up +) down
which the body creeps on a side-hill (SIDEHILL_CORNERING_STIFFNESS_PER_RAD = C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TRACK_M = 0.26  # TerraSentia's track width (EarthSense's published dimensions)
BODY_LENGTH_M = 0.54  # TerraSentia footprint, approximate
BODY_WIDTH_M = 0.32  # TerraSentia footprint with wheels, approximate
SKID_FACTOR = 1.5  # effective track / geometric track for a 4-wheel skid-steer on soil
TAU_SPEED_S = 0.20  # actuator lag on forward speed
TAU_YAW_RATE_S = 0.12  # actuator lag on yaw rate
# The paper's robot was driven at 1.4 m/s "or more" (stress testing: oscillations from
# latency set in there, not the drive); the top speed leaves the speed loop headroom over it.
MAX_SPEED_MPS = 1.6
MAX_YAW_RATE_RADPS = 2.0
MAX_ACCEL_MPS2 = 1.5
MAX_YAW_ACCEL_RADPS2 = 6.0
DISTURBANCE_YAW_RADPS = 0.04  # std of the yaw-rate disturbance
DISTURBANCE_LATERAL_MPS = 0.01  # std of the sideways drift
DISTURBANCE_TAU_S = 0.8  # correlation time of both disturbances
# Side-hill creep. Holding the body on a side slope θ takes a side force m·g·sin θ from the
# tyres, which they give by slipping sideways at a slip angle α = sin θ / C, C the side force
# per unit load per radian of slip angle; rolling at speed v the body then creeps downhill at
# v·tan α ≈ v·sin θ / C, and not at all standing (static friction holds it). Design choice,
# not fitted to a robot: C = 5 /rad (a side force of a tenth of the load at 1.1° of slip, a
# soft tyre on loose soil): on a 6° side-hill at 0.6 m/s, 1.2 cm/s downhill.
SIDEHILL_CORNERING_STIFFNESS_PER_RAD = 5.0


def _clamp(v: float, lo: float, hi: float) -> float:
    """np.clip for one float, without numpy's per-call overhead (hot in closed-loop runs)."""
    return float(lo if v < lo else hi if v > hi else v)


@dataclass
class BodyState:
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float = 0.0
    yaw_rate_radps: float = 0.0
    true_speed_mps: float = 0.0
    true_yaw_rate_radps: float = 0.0


@dataclass
class SkidSteer:
    """The body; ``step`` advances it by dt under the current command."""

    state: BodyState
    yaw_slip: float = 0.1
    speed_slip: float = 0.03
    track_m: float = TRACK_M
    body_width_m: float = BODY_WIDTH_M
    body_length_m: float = BODY_LENGTH_M
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    # sustained side slope under the body, left side up +: it creeps towards its right
    side_slope_rad: float = 0.0
    command_speed_mps: float = 0.0
    command_yaw_rate_radps: float = 0.0
    _w_yaw: float = 0.0
    _w_lat: float = 0.0
    # (dt, lag and disturbance factors) of the last step: the physics step is nearly always
    # the same dt, and four exp/sqrt per tick add up in the fast loop
    _factors: tuple[float, float, float, float, float] = field(
        default=(math.nan, 0.0, 0.0, 0.0, 0.0), init=False, repr=False
    )

    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        if not (math.isfinite(speed_mps) and math.isfinite(yaw_rate_radps)):
            raise ValueError(f"drive command must be finite, got ({speed_mps}, {yaw_rate_radps})")
        self.command_speed_mps = _clamp(speed_mps, -MAX_SPEED_MPS, MAX_SPEED_MPS)
        self.command_yaw_rate_radps = _clamp(
            yaw_rate_radps, -MAX_YAW_RATE_RADPS, MAX_YAW_RATE_RADPS
        )

    def _step_factors(self, dt_s: float) -> tuple[float, float, float, float, float]:
        if self._factors[0] != dt_s:
            a = math.exp(-dt_s / DISTURBANCE_TAU_S)
            self._factors = (
                dt_s,
                1 - math.exp(-dt_s / TAU_SPEED_S),
                1 - math.exp(-dt_s / TAU_YAW_RATE_S),
                a,
                math.sqrt(1 - a * a),
            )
        return self._factors

    def step(self, dt_s: float) -> None:
        s = self.state
        _, lag_speed, lag_yaw, a, b = self._step_factors(dt_s)
        dv = (self.command_speed_mps - s.speed_mps) * lag_speed
        dw = (self.command_yaw_rate_radps - s.yaw_rate_radps) * lag_yaw
        s.speed_mps += _clamp(dv, -MAX_ACCEL_MPS2 * dt_s, MAX_ACCEL_MPS2 * dt_s)
        s.yaw_rate_radps += _clamp(dw, -MAX_YAW_ACCEL_RADPS2 * dt_s, MAX_YAW_ACCEL_RADPS2 * dt_s)
        # Disturbances: Ornstein–Uhlenbeck, scaled with speed (a parked robot does not drift).
        self._w_yaw = a * self._w_yaw + b * DISTURBANCE_YAW_RADPS * self.rng.standard_normal()
        self._w_lat = a * self._w_lat + b * DISTURBANCE_LATERAL_MPS * self.rng.standard_normal()
        moving = min(1.0, abs(s.speed_mps) / 0.2)
        s.true_speed_mps = s.speed_mps * (1 - self.speed_slip)
        s.true_yaw_rate_radps = s.yaw_rate_radps * (1 - self.yaw_slip) + moving * self._w_yaw
        lateral = moving * self._w_lat
        if self.side_slope_rad:
            lateral -= (
                abs(s.true_speed_mps)
                * math.sin(self.side_slope_rad)
                / SIDEHILL_CORNERING_STIFFNESS_PER_RAD
            )
        mid_yaw = s.yaw_rad + 0.5 * s.true_yaw_rate_radps * dt_s
        c, sn = math.cos(mid_yaw), math.sin(mid_yaw)
        s.x_m += (s.true_speed_mps * c - lateral * sn) * dt_s
        s.y_m += (s.true_speed_mps * sn + lateral * c) * dt_s
        yaw = s.yaw_rad + s.true_yaw_rate_radps * dt_s
        s.yaw_rad = math.atan2(math.sin(yaw), math.cos(yaw))

    def wheel_speeds_mps(self) -> tuple[float, float]:
        """(left, right) wheel surface speeds: what the motors turn, not what the body does."""
        s = self.state
        half = 0.5 * SKID_FACTOR * self.track_m
        return s.speed_mps - s.yaw_rate_radps * half, s.speed_mps + s.yaw_rate_radps * half

    def place(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Put the robot down at a pose, standing still (what a person does at an intervention)."""
        self.state = BodyState(x_m, y_m, yaw_rad)
        self.command_speed_mps = self.command_yaw_rate_radps = 0.0
        self._w_yaw = self._w_lat = 0.0

    def footprint_contains(
        self, points_xy: np.ndarray, margin_m: np.ndarray | float = 0.0
    ) -> np.ndarray:
        """Which world points (N, 2) lie within the body footprint grown by ``margin_m``."""
        s = self.state
        c, sn = math.cos(s.yaw_rad), math.sin(s.yaw_rad)
        d = np.asarray(points_xy, float) - np.array([s.x_m, s.y_m])
        fwd = d[:, 0] * c + d[:, 1] * sn
        left = -d[:, 0] * sn + d[:, 1] * c
        return (np.abs(fwd) <= 0.5 * self.body_length_m + margin_m) & (
            np.abs(left) <= 0.5 * self.body_width_m + margin_m
        )
