"""What a frame shows that changes how the network errs: the condition of each frame, for
the conditional error model (``sim.noise_perception``).

A frame's condition is the first of these that holds:

- ``occluded``: a leaf lies over the lens (``sim.sensors.CameraEffects``: the frame's
  ``FrameEffects.lens_leaf``, drawn with or without pixels, so the error model's runs see the
  leaves a rendered run of the same seed sees). A dark blur over a third of the image is
  what the network answers through, whatever the rows do;
- ``gap``: a row of the robot's lane has no plant over ``GAP_IN_VIEW_M`` or more of the
  stretch the camera sees well (``VIEW_M`` ahead of the camera, along the row). The network
  then sees one row, or none;
- ``weeds``: the field's lane has at least ``WEEDY_PER_M2`` weeds a square metre;
- ``clear``: neither.

Crop and growth stage come from the scenario. An error model fitted before ``occluded``
existed has no such bins; its frames are judged without it (``FrameConditions(occlusion=False)``)
so that a leaf's frames keep the gap, weeds or clear bin they were fitted in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from sim.field import Field
    from sim.world import SimWorld

CONDITIONS = ("occluded", "gap", "weeds", "clear")  # in the order a frame is given one
# The camera (0.32 m up, pitched 10° down, 0.25 m ahead of the body) sees a row's plants
# clearly from about 0.5 m to 4 m ahead; beyond, rows merge into the canopy.
VIEW_M = (0.5, 4.0)
GAP_IN_VIEW_M = 1.0  # a lane row bare for this long in view: the network misses a row
WEEDY_PER_M2 = 1.0  # the shipped weedy scenarios have 2 and 5 a square metre, the rest none
ROW_MATCH_SHARE = 0.25  # a plant belongs to a row within this share of the row spacing


@dataclass(frozen=True)
class LaneRows:
    """The arc lengths of the plants of the lane's two rows, sorted, for gap queries."""

    left_s_m: NDArray[np.float64]
    right_s_m: NDArray[np.float64]

    @classmethod
    def of(cls, field: Field) -> LaneRows:
        s = field.stalk_s
        x, y, h = field.centre.at(s)
        e = -(field.stalk_xy[:, 0] - x) * np.sin(h) + (field.stalk_xy[:, 1] - y) * np.cos(h)
        tol = ROW_MATCH_SHARE * field.scenario.crop.row_spacing_m
        left = np.abs(e - field.row_offset(field.left_row, s)) < tol
        right = np.abs(e - field.row_offset(field.right_row, s)) < tol
        return cls(np.sort(s[left]), np.sort(s[right]))

    @staticmethod
    def longest_bare_m(plants_s: NDArray[np.float64], lo_m: float, hi_m: float) -> float:
        """The longest stretch of [lo, hi] without a plant of the row."""
        i, j = np.searchsorted(plants_s, [lo_m, hi_m])
        edges = np.concatenate([[lo_m], plants_s[i:j], [hi_m]])
        return float(np.max(np.diff(edges)))

    def gap_in_view(self, camera_s_m: float) -> bool:
        lo, hi = camera_s_m + VIEW_M[0], camera_s_m + VIEW_M[1]
        return (
            max(
                self.longest_bare_m(self.left_s_m, lo, hi),
                self.longest_bare_m(self.right_s_m, lo, hi),
            )
            >= GAP_IN_VIEW_M
        )


@dataclass
class FrameConditions:
    """The condition of the world's frames; the lane's plants are indexed once per field."""

    world: SimWorld
    occlusion: bool = True  # False: no frame is ``occluded`` (a model fitted without it)
    _rows: LaneRows | None = None

    def __call__(self) -> str:
        effects = self.world.frame_effects
        if self.occlusion and effects is not None and effects.lens_leaf is not None:
            return "occluded"
        if self._rows is None:
            self._rows = LaneRows.of(self.world.field)
        s, _, _ = self.world.lane_position()
        camera_s = s + self.world.scenario.camera.forward_m
        if self._rows.gap_in_view(camera_s):
            return "gap"
        if self.world.scenario.ground.weeds_per_m2 >= WEEDY_PER_M2:
            return "weeds"
        return "clear"
