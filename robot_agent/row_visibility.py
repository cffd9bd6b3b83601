"""Row visibility: is there crop where perception says each row is?

The regression network answers φ and d on every frame, also when a row is missing for
metres (a long emergence gap): then it keeps answering d ≈ ½ with σ below safety's limits
(issue 17, "blind-but-confident"). This check asks the image itself. The predicted rows
(φ, d, the lane width W and the camera's height, roll and pitch) are projected into the frame
as a thin band standing on each row line: ground points ``FORWARD_M`` ahead of the camera
along the row, ±``LATERAL_M`` across it, up to ``HEIGHT_M`` above the ground — where stalk
bases and the lowest leaves are (and, under an open sky, a far band ``FAR_FORWARD_M`` ahead). Two kinds of evidence say a row stands there:

- green: the mean excess green (2G − R − B) / (R + G + B) of the band's pixels. Plants on
  soil (early corn, soybean) are green, soil and residue are not.
- upright: how much the band's gradient energy is across (vertical edges) rather than along
  (horizontal edges) the image, (ΣIx² − ΣIy²) / (ΣIx² + ΣIy²) in [−1, 1]. Late in the season
  the stalks' lower parts are brown like soil, but they stand upright; soil does not.

Upright structure also comes from residue straws and shadow edges on open soil, so it counts
only under a closed canopy: when the top third of the frame is mostly green (``CANOPY_*``;
early corn and soybean show sky and soil there, late corn and mid soybean leaves). Each kind
of evidence is scaled so that its threshold maps to ½, and a row's visibility is the larger
of those that count, in [0, 1]: a row is *seen* at ≥ ½. The thresholds were chosen on rendered frames of the
standard suite and of long-gap fields, with the shipped model's own φ and d (docs/perception.md,
"Knowing when a row is not seen", gives the command and the rates).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera, CameraPose
from cropfollow.keypoints import CameraGeometry

# The band on each row line. Near the camera the rows leave the frame through its sides; far
# out a row is a few pixels wide and the neighbouring rows crowd in.
FORWARD_M = (0.5, 2.5)  # [m] ahead of the camera along the row
FORWARD_SAMPLES = 12
LATERAL_M = (
    0.05  # [m] either side of the row line: plant offset std 1.5 cm + d error (σ ≈ 0.04 × W)
)
LATERAL_SAMPLES = 5
HEIGHT_M = 0.3  # [m] above the ground: stalk bases and lowest leaves, under the canopy
HEIGHT_SAMPLES = 6
# Under an open sky the row further out is checked too: there a gap shows before the robot
# reaches it, while the network's heading already bends towards the rows it still sees.
FAR_FORWARD_M = (2.5, 4.0)  # [m]
FAR_FORWARD_SAMPLES = 8
MIN_BAND_PIXELS = 40  # fewer of the band's 360 samples in the frame: the row is out of view

# Thresholds (measured: docs/perception.md, "Knowing when a row is not seen").
GREEN_THRESHOLD = 0.20  # excess green; plants on soil give 0.3–0.5, soil and residue ≤ 0.17
UPRIGHT_THRESHOLD = -0.10  # gradient orientation; stalks give > 0, bare soil about −0.3
SEEN_AT = 0.5  # visibility at or above this: the row is seen
CANOPY_GREEN = 0.15  # a pixel of excess green above this is leaf (soil, sky, residue: below)
CANOPY_CLOSED_AT = 0.5  # share of leaf pixels in the frame's top third (early ≤ 0.34, late ≥ 0.58)

CAMERA_HEIGHT_M = 0.32  # [m] the simulator's and TerraSentia's camera over level ground
LANE_WIDTH_M = 0.76  # [m] corn in 30-inch rows (robot_agent.estimator.LANE_WIDTH_M)

ROW_NAMES = ("left", "right")


@dataclass(frozen=True)
class VisibilityConfig:
    """What the check needs from the robot beside its camera geometry."""

    lane_width_m: float = LANE_WIDTH_M
    camera_height_m: float = CAMERA_HEIGHT_M
    green_threshold: float = GREEN_THRESHOLD
    upright_threshold: float = UPRIGHT_THRESHOLD

    def __post_init__(self) -> None:
        if not (self.lane_width_m > 0 and self.camera_height_m > 0):
            raise ValueError(
                "row visibility needs a positive lane width and camera height, got "
                f"{self.lane_width_m} m and {self.camera_height_m} m"
            )
        if not -1.0 < self.upright_threshold < 1.0 or not self.green_threshold > 0:
            raise ValueError("the upright threshold lies in (−1, 1) and the green one above 0")


DEFAULT_VISIBILITY = VisibilityConfig()  # frozen: a shared default, never changed


@dataclass(frozen=True)
class RowEvidence:
    green: float  # mean excess green of the near band (nan: out of view)
    far_green: float  # ... of the far band (nan: out of view)
    upright: float  # gradient orientation of the near band in [−1, 1] (nan: out of view)
    pixels: int  # near-band samples inside the frame
    canopy_closed: bool  # the frame's top third is mostly leaves: upright evidence counts


def seen(visibility: float) -> bool:
    return visibility >= SEEN_AT


def unseen_rows(visibility: tuple[float, float] | None) -> tuple[str, ...]:
    """The names of the rows that are not seen ("left", "right"); none when not measured."""
    if visibility is None:
        return ()
    return tuple(name for name, v in zip(ROW_NAMES, visibility, strict=True) if not seen(v))


def excess_green(image_bgr: NDArray[np.uint8]) -> NDArray[np.float32]:
    """(2G − R − B) / (R + G + B) per pixel (any leading shape, BGR last), in [−1, 2]."""
    f = image_bgr.astype(np.float32)
    b, g, r = f[..., 0], f[..., 1], f[..., 2]
    return (2.0 * g - r - b) / (r + g + b + 1.0)


def canopy_closed(image_bgr: NDArray[np.uint8]) -> bool:
    """Whether leaves fill the frame's top third (a closed canopy over the lane); every
    second pixel each way is plenty for a share."""
    top = excess_green(image_bgr[: max(1, image_bgr.shape[0] // 3) : 2, ::2])
    return float(np.mean(top > CANOPY_GREEN)) >= CANOPY_CLOSED_AT


def _grid(forward_m: tuple[float, float], samples: int) -> NDArray[np.float64]:
    x, lat, z = np.meshgrid(
        np.linspace(*forward_m, samples),
        np.linspace(-LATERAL_M, LATERAL_M, LATERAL_SAMPLES),
        np.linspace(0.0, HEIGHT_M, HEIGHT_SAMPLES),
        indexing="ij",
    )
    return np.stack([x.ravel(), lat.ravel(), z.ravel()], axis=1)


def band_pixels(
    camera: Camera,
    pose: CameraPose,
    lateral_m: float,
    forward_m: tuple[float, float] = FORWARD_M,
    samples: int = FORWARD_SAMPLES,
) -> NDArray[np.int64]:
    """(N, 2) integer pixels (x, y) of the band standing on the row line ``lateral_m`` left
    of the camera (negative: right) from ``forward_m`` ahead, in the row frame of ``pose``;
    only those in the frame. Near the camera several samples fall on one pixel, which then
    counts several times: the band's mean weights the ground evenly, not the pixels."""
    pts = _grid(forward_m, samples)
    pts[:, 1] += lateral_m
    px = camera.project(pose.to_camera(pts))
    px = px[np.isfinite(px).all(axis=1)]
    px = px[camera.contains(px)]
    ij = np.rint(px).astype(np.int64)
    ij[:, 0] = np.clip(ij[:, 0], 0, camera.width - 1)
    ij[:, 1] = np.clip(ij[:, 1], 0, camera.height - 1)
    return ij


def _upright(grey: NDArray[np.float32], ij: NDArray[np.int64]) -> float:
    """(ΣIx² − ΣIy²) / (ΣIx² + ΣIy²) at the pixels ``ij``, with Sobel gradients computed on
    the pixels' bounding box only."""
    x0, y0 = np.maximum(ij.min(axis=0) - 1, 0)
    x1, y1 = ij.max(axis=0) + 2
    roi = grey[y0:y1, x0:x1]
    gx = cv2.Sobel(roi, cv2.CV_32F, 1, 0, ksize=3)[ij[:, 1] - y0, ij[:, 0] - x0]
    gy = cv2.Sobel(roi, cv2.CV_32F, 0, 1, ksize=3)[ij[:, 1] - y0, ij[:, 0] - x0]
    ex, ey = float(np.sum(gx * gx)), float(np.sum(gy * gy))
    return (ex - ey) / (ex + ey) if ex + ey > 0 else -1.0


def _green(image_bgr: NDArray[np.uint8], ij: NDArray[np.int64]) -> float:
    if len(ij) < MIN_BAND_PIXELS:
        return math.nan
    return float(np.mean(excess_green(image_bgr[ij[:, 1], ij[:, 0]])))


def row_evidence(
    image_bgr: NDArray[np.uint8],
    heading_deg: float,
    distance_ratio: float,
    geometry: CameraGeometry,
    config: VisibilityConfig = DEFAULT_VISIBILITY,
    tilt_deg: tuple[float, float] = (0.0, 0.0),
) -> tuple[RowEvidence, RowEvidence]:
    """The green and upright evidence on the (left, right) row lines perception predicts."""
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"row visibility needs a BGR frame (H, W, 3), got {image_bgr.shape}")
    h, w = image_bgr.shape[:2]
    cam = geometry.camera
    if (cam.width, cam.height) != (w, h):
        cam = cam.resized(w, h)
    pose = CameraPose(
        config.camera_height_m,
        geometry.roll_deg + tilt_deg[0],
        geometry.pitch_deg + tilt_deg[1],
        heading_deg,
    )
    d = min(max(distance_ratio, 0.0), 1.0)
    closed = canopy_closed(image_bgr)
    grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY).astype(np.float32) if closed else None
    out = []
    for lateral in (d * config.lane_width_m, -(1.0 - d) * config.lane_width_m):
        ij = band_pixels(cam, pose, lateral)
        far = band_pixels(cam, pose, lateral, FAR_FORWARD_M, FAR_FORWARD_SAMPLES)
        green = _green(image_bgr, ij)
        upright = math.nan
        if math.isfinite(green):
            upright = _upright(grey, ij) if grey is not None else -1.0
        out.append(RowEvidence(green, _green(image_bgr, far), upright, len(ij), closed))
    return out[0], out[1]


def visibility_from(evidence: RowEvidence, config: VisibilityConfig = DEFAULT_VISIBILITY) -> float:
    """One row's visibility in [0, 1] (½ at a threshold; 0 when out of view). Under an open
    sky the row must be green near and far (where the far band is in view); under a closed
    canopy the near band must be green or upright."""
    if not (math.isfinite(evidence.green) and math.isfinite(evidence.upright)):
        return 0.0
    green = evidence.green
    if evidence.canopy_closed:
        upright = 0.5 * (evidence.upright + 1.0) / (config.upright_threshold + 1.0)
        score = max(0.5 * green / config.green_threshold, upright)
    else:
        if math.isfinite(evidence.far_green):
            green = min(green, evidence.far_green)
        score = 0.5 * green / config.green_threshold
    return float(min(max(score, 0.0), 1.0))


def row_visibility(
    image_bgr: NDArray[np.uint8],
    heading_deg: float,
    distance_ratio: float,
    geometry: CameraGeometry,
    config: VisibilityConfig = DEFAULT_VISIBILITY,
    tilt_deg: tuple[float, float] = (0.0, 0.0),
) -> tuple[float, float]:
    """(left, right) visibility in [0, 1] of the rows where perception puts them."""
    left, right = row_evidence(image_bgr, heading_deg, distance_ratio, geometry, config, tilt_deg)
    return visibility_from(left, config), visibility_from(right, config)
