"""The ground-truthing figure: an annotation and the frame after each of the paper's steps.

Four panels, left to right: as annotated; roll corrected; pitch corrected (horizon through
the principal point's row); heading corrected (rows' vanishing point on the principal point),
with the two row intercepts that give d marked on the bottom row. Colours: horizon yellow,
left row red, right row blue, stalks green, principal point white.
"""

from __future__ import annotations

import numpy as np

from cropfollow.camera import Camera, FloatArray, warp_segments
from cropfollow.drawing import Image, draw_cross, draw_segment
from cropfollow.rows import Annotation, ground_truth_steps

HORIZON = (250, 210, 40)
LEFT_ROW = (235, 60, 50)
RIGHT_ROW = (60, 120, 240)
STALK = (70, 200, 90)
CENTRE = (255, 255, 255)
BACKGROUND = (24, 28, 24)
BORDER = (90, 90, 90)
SCALE = 2  # each panel is drawn at twice the camera's resolution
GAP_PX = 8


def _line_segment(line: FloatArray, camera: Camera) -> tuple[FloatArray, FloatArray]:
    """A long segment of an infinite homogeneous line, for drawing."""
    a, b, c = line
    p0 = -c * np.array([a, b]) / (a * a + b * b)
    d = np.array([-b, a]) * 4 * (camera.width + camera.height)
    return p0 - d, p0 + d


def figure(annotation: Annotation, camera: Camera) -> Image:
    """Render the four panels side by side as one RGB image."""
    steps = ground_truth_steps(annotation, camera)
    w, h = camera.width * SCALE, camera.height * SCALE
    canvas = np.empty((h + 2 * GAP_PX, 4 * w + 5 * GAP_PX, 3), np.uint8)
    canvas[:] = BORDER
    homographies = [np.eye(3), steps.h_roll, steps.h_pitch, steps.h_heading]
    total = np.eye(3)
    horizon_seg = np.asarray(_line_segment(steps.horizon_px, camera))
    for i, hom in enumerate(homographies):
        total = hom @ total
        panel = np.empty((h, w, 3), np.uint8)
        panel[:] = BACKGROUND

        def draw(segment: FloatArray, colour: tuple[int, int, int], thick: int = 3) -> None:
            p, q = warp_segments(total, [segment])[0] * SCALE  # noqa: B023 — drawn at once
            draw_segment(panel, p, q, colour, thick)  # noqa: B023

        if i < 3:  # after heading correction the horizon is unchanged from the pitch step
            draw(horizon_seg, HORIZON, 1 if annotation.horizon is None else 3)
        else:
            draw(horizon_seg, HORIZON, 1)
        for stalk in annotation.stalks:
            draw(np.asarray(stalk), STALK, 3)
        draw(np.asarray(annotation.left_row), LEFT_ROW)
        draw(np.asarray(annotation.right_row), RIGHT_ROW)
        draw_cross(panel, (camera.cx * SCALE, camera.cy * SCALE), 10, CENTRE)
        if i == 3:
            bottom = (camera.height - 1) * SCALE
            draw_segment(panel, (0, bottom), (w - 1, bottom), CENTRE, 1)
            draw_segment(panel, (camera.cx * SCALE, 0), (camera.cx * SCALE, h - 1), CENTRE, 1)
        x0 = GAP_PX + i * (w + GAP_PX)
        canvas[GAP_PX : GAP_PX + h, x0 : x0 + w] = panel
    return canvas
