"""The robot's hardware as typing Protocols: what the agent reads and commands.

The same agent code drives a real robot (drivers implement these) or the simulator
(``sim.world`` implements them). Every sample carries the monotonic time at which its data
was measured (``stamp_s``), not when it was read (DESIGN.md, "Conventions").
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class CameraFrame:
    """One BGR uint8 frame (H, W, 3) and its capture time; ``tilt_deg``: the body's (roll,
    pitch) when it was captured, from the IMU, where the agent has one that measures them
    (keypoint models add it to the camera's mount; None: level)."""

    image: NDArray[np.uint8]
    stamp_s: float
    seq: int
    tilt_deg: tuple[float, float] | None = None


@dataclass(frozen=True)
class ImuSample:
    """Gyro yaw rate about the body's up axis (counter-clockwise positive), rad/s; and, from
    an IMU that fuses its accelerometer, the body's roll and pitch relative to gravity in
    degrees (pitch nose-down positive, roll as the camera's; None from a gyro alone)."""

    stamp_s: float
    yaw_rate_radps: float
    roll_deg: float | None = None
    pitch_deg: float | None = None


@dataclass(frozen=True)
class OdometrySample:
    """Wheel surface speeds from the encoders (each side's average), m/s."""

    stamp_s: float
    left_wheel_mps: float
    right_wheel_mps: float

    @property
    def speed_mps(self) -> float:
        return 0.5 * (self.left_wheel_mps + self.right_wheel_mps)


@dataclass(frozen=True)
class LidarScan:
    """A planar scan, counter-clockwise from ``angle_min_rad`` (0 = forward, REP 103).

    ``ranges_m`` holds ``inf`` where a beam returned nothing within ``range_max_m``.
    """

    stamp_s: float
    angle_min_rad: float
    angle_increment_rad: float
    range_max_m: float
    ranges_m: NDArray[np.float64]

    def angles_rad(self) -> NDArray[np.float64]:
        return self.angle_min_rad + self.angle_increment_rad * np.arange(len(self.ranges_m))

    def points_m(self) -> NDArray[np.float64]:
        """Returned points (N, 2) in the sensor frame: x forward, y left."""
        a = self.angles_rad()
        hit = np.isfinite(self.ranges_m)
        r = self.ranges_m[hit]
        return np.column_stack([r * np.cos(a[hit]), r * np.sin(a[hit])])


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Monotonic seconds."""
        ...


@runtime_checkable
class Camera(Protocol):
    def read(self) -> CameraFrame | None:
        """The newest frame not yet read, or None when there is none (yet)."""
        ...


@runtime_checkable
class Imu(Protocol):
    def read(self) -> ImuSample | None:
        """The newest gyro sample, or None when the IMU has produced none."""
        ...


@runtime_checkable
class Odometry(Protocol):
    def read(self) -> OdometrySample | None:
        """The newest wheel-speed sample, or None when the encoders have produced none."""
        ...


@runtime_checkable
class Lidar(Protocol):
    def read(self) -> LidarScan | None:
        """The newest scan not yet read, or None."""
        ...


@runtime_checkable
class Drive(Protocol):
    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        """Set the body's forward speed and yaw rate targets; the drive applies its limits."""
        ...

    def stop(self) -> None:
        """Brake to standstill."""
        ...


class MonotonicClock:
    """A real robot's clock: ``time.monotonic()``, the time base every stamp uses."""

    def now(self) -> float:
        return time.monotonic()
