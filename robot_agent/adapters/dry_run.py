"""The dry-run drive: commands nothing, and says so.

For running the agent on a real camera (or a video file) before the robot's motor driver is
installed: perception, estimation, safety and the controller all run and are logged, and
the commands they would send are counted here, but no motor moves. It is not a simulated
robot: the encoders and gyro (if any) read the real, standing robot.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from robot_agent.adapters import AdapterContext

DRY_RUN_NOTICE = "dry run: the drive adapter commands nothing; no motor will move"


class DryRunDrive:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.commands = 0
        self.stops = 0
        self.last_command: tuple[float, float] | None = None

    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        with self._lock:
            self.commands += 1
            self.last_command = (speed_mps, yaw_rate_radps)

    def stop(self) -> None:
        with self._lock:
            self.stops += 1
            self.last_command = (0.0, 0.0)


class NoSensor:
    """An IMU or encoders that are not fitted: every read is None (the agent runs without
    them, and safety reports them missing)."""

    def read(self) -> None:
        return None


def make_drive(options: dict[str, Any], context: AdapterContext) -> DryRunDrive:
    """``[drive] adapter = "dry-run"`` (no options)."""
    if options:
        raise ValueError(f"the dry-run drive takes no options, got {', '.join(sorted(options))}")
    return DryRunDrive()


def make_none(options: dict[str, Any], context: AdapterContext) -> NoSensor:
    """``[imu] adapter = "none"`` / ``[odometry] adapter = "none"``: not fitted."""
    if options:
        raise ValueError(f"'none' takes no options, got {', '.join(sorted(options))}")
    return NoSensor()
