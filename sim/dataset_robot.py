"""A dataset run's own robot size, drawn per run (``cropfollow sim dataset --randomise-robot``).

What a robot's size changes in its camera's frames is where the camera can be: a wider body
weaves less far across the lane before it meets the rows, so its d stays nearer ½, and a
longer body carries the camera further ahead of the turning centre, which couples heading
and lateral offset differently. Each run draws a track; the footprint and the camera's
place on the body scale from TerraSentia's (sim/robot.py), and the zig-zag driver keeps the
same clearance to the row lines as the default robot has.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sim.robot import BODY_LENGTH_M, BODY_WIDTH_M, TRACK_M
from sim.scenario import Scenario

# [m] design choice: narrower than TerraSentia up to a body that still leaves ~0.1 m of a
# 0.76 m lane either side; the footprint keeps TerraSentia's wheel overhang and proportions
ROBOT_TRACK_M = (0.20, 0.45)
WHEEL_OVERHANG_M = BODY_WIDTH_M - TRACK_M  # footprint width beyond the track (wheels)
CAMERA_FORWARD_SHARE = 0.25 / BODY_LENGTH_M  # the default camera 0.25 m ahead on a 0.54 m body
MIN_WEAVE_M = 0.05  # [m] the smallest weave amplitude a run keeps, so d still varies
# labels.csv columns written only with randomise_robot
ROBOT_COLUMNS = ("robot_track_m", "robot_body_width_m", "camera_forward_m")


@dataclass(frozen=True)
class RobotSize:
    track_m: float

    @property
    def body_width_m(self) -> float:
        return self.track_m + WHEEL_OVERHANG_M

    @property
    def body_length_m(self) -> float:
        return self.body_width_m * BODY_LENGTH_M / BODY_WIDTH_M

    @property
    def camera_forward_m(self) -> float:
        return CAMERA_FORWARD_SHARE * self.body_length_m

    def applied_to(self, scenario: Scenario) -> Scenario:
        """The scenario with this robot's body and the camera at its place on it."""
        return replace(
            scenario,
            robot=replace(
                scenario.robot,
                track_m=self.track_m,
                body_width_m=self.body_width_m,
                body_length_m=self.body_length_m,
            ),
            camera=replace(scenario.camera, forward_m=self.camera_forward_m),
        )

    def max_weave_m(self, default_weave_m: float) -> float:
        """The body-centre weave that leaves this body the default robot's clearance."""
        return max(MIN_WEAVE_M, default_weave_m - 0.5 * (self.body_width_m - BODY_WIDTH_M))

    def columns(self) -> dict[str, str]:
        return {
            "robot_track_m": f"{self.track_m:.4f}",
            "robot_body_width_m": f"{self.body_width_m:.4f}",
            "camera_forward_m": f"{self.camera_forward_m:.4f}",
        }


def draw_robot_size(rng: np.random.Generator) -> RobotSize:
    return RobotSize(float(rng.uniform(*ROBOT_TRACK_M)))
