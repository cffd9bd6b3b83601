"""Row visibility: is there crop where perception says each row is?

The regression network answers φ and d on every frame, also when a row is missing for
metres (a long emergence gap): early in the season it then keeps answering d near ½ with σ
under safety's limits while the robot drifts into the gap (issue 17, "blind-but-confident").
This check asks the image itself. The predicted rows (φ, d, the lane width W and the
camera's height, roll and pitch) are projected into the frame as thin bands standing on
each row line: ground points ``FORWARD_M`` ahead of the camera along the row, ±``LATERAL_M``
across it, up to ``HEIGHT_M`` above the ground — where
the plants stand on it. The evidence is the bands' mean excess green (2G − R − B) / (R + G + B):
plants on soil are green, soil and residue are not. A row's visibility is its band's green
scaled so that ``GREEN_THRESHOLD`` maps to ½, in [0, 1]; a row is *seen* at ≥ ½.

Under a closed canopy (the top third of the frame mostly leaves: late corn, mid soybean)
leaves hang into every band and the stalks' lower parts are brown like soil, so green says
nothing there. There the network's own σ of d tells: it stays near 0.04 on rows that are
there and rises to 0.08–0.10 when both rows are gone (while d still says ½); both rows get
the visibility ``½ · CANOPY_SIGMA_RATIO / σ_d`` (capped at 1), so they count as not seen from
``CANOPY_SIGMA_RATIO`` on. A network without σ gives None there (not measured). The thresholds and their false-alarm and hit rates on rendered frames with
the shipped network's own φ and d: docs/perception.md, "Knowing when a row is not seen".

σ's level under a closed canopy is the field's own (weeds raise it), so the agent also keeps
a ``CanopySigmaReference`` for its row: a result over the fixed floor but under
``CANOPY_SIGMA_RISE`` times the row's recent level (at most ``CANOPY_SIGMA_CEILING``) is
*unsure*: not fused, and part of a miss to safety (robot_agent.agent, safety.UNSURE_MISS).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera, CameraPose
from cropfollow.keypoints import CameraGeometry

# The band on each row line. Nearer the camera the rows leave the frame through its sides;
# further out a row is a pixel or two wide (8 cm soybean at 2.5–4 m: too little green).
FORWARD_M = (0.5, 2.5)  # [m] ahead of the camera along the row
FORWARD_SAMPLES = 12
LATERAL_M = (
    0.05  # [m] either side of the row line: plant offset std 1.5 cm + d error (σ ≈ 0.04 × W)
)
LATERAL_SAMPLES = 5
# Low, so that a band over a gap looks at the soil just behind the row line, not past it at
# the next row's plants (a 0.3 m band did: its mean green over a gap matched 8 cm soybean's).
HEIGHT_M = 0.1  # [m] above the ground: plant bases and the lowest leaves
HEIGHT_SAMPLES = 3
MIN_BAND_PIXELS = 40  # fewer of the near band's 180 samples in the frame: out of view

# Thresholds (measured: docs/perception.md, "Knowing when a row is not seen").
GREEN_THRESHOLD = (
    0.07  # excess green: bands on early plants 0.14–0.5 (8 cm soybean the least), soil ≈ 0
)
SEEN_AT = 0.5  # visibility at or above this: the row is seen
CANOPY_GREEN = 0.15  # a pixel of excess green above this is leaf (soil, sky, residue: below)
CANOPY_CLOSED_AT = 0.5  # share of leaf pixels in the top third: early ≤ 0.34, late ≥ 0.58
# Under a closed canopy: the σ of d from which both rows count as not seen. On 411 late and
# mid-season frames with both rows there σ_d never reached it (p99 0.075); in
# heldout-long-gaps seed 4, where both rows are gone for 8.7 m, 84% of frames did.
CANOPY_SIGMA_RATIO = 0.08
# σ_d's level under a closed canopy is the field's. With both rows there (frames near the
# lane centre; docs/perception.md, "Weeds under a closed canopy"): median 0.038 on late corn,
# 0.045–0.047 on mid soybean, 0.056 on soybean-mid-weedy (4 weeds a square metre), where 5%
# of them passed 0.08; in heavier weeds a metre of such results stopped the robot as if both
# rows were gone. So the agent also judges σ against its row's recent level: a result is
# unsure below this many times the median of its last closed-canopy results the floor saw
# both rows in. Weedy soybean's p99 was 1.63x its median; both rows gone were 2.1x soybean's
# level, 2.5x corn's.
CANOPY_SIGMA_RISE = 1.7
# ... and the bar never above this: with both rows gone σ_d's median was 0.096 on corn and
# 0.100 on soybean; a bar over it lets much of such a gap pass (without a ceiling, a row
# whose left row was missing from its start raised the bar until both rows gone passed as
# seen, and the robot left its lane in soybean-mid-long-gaps, commit 5a6632b)
CANOPY_SIGMA_CEILING = 0.09
CANOPY_REFERENCE_RESULTS = 200  # the recent level: 10 s of results at 20 FPS
CANOPY_REFERENCE_MIN_RESULTS = 40  # fewer (2 s): CANOPY_SIGMA_RATIO alone

CAMERA_HEIGHT_M = 0.32  # [m] the simulator's and TerraSentia's camera over level ground
LANE_WIDTH_M = 0.76  # [m] corn in 30-inch rows (robot_agent.estimator.LANE_WIDTH_M)

ROW_NAMES = ("left", "right")


@dataclass(frozen=True)
class VisibilityConfig:
    """What the check needs from the robot beside its camera geometry."""

    lane_width_m: float = LANE_WIDTH_M
    camera_height_m: float = CAMERA_HEIGHT_M
    green_threshold: float = GREEN_THRESHOLD

    def __post_init__(self) -> None:
        if not (self.lane_width_m > 0 and self.camera_height_m > 0):
            raise ValueError(
                "row visibility needs a positive lane width and camera height, got "
                f"{self.lane_width_m} m and {self.camera_height_m} m"
            )
        if not self.green_threshold > 0:
            raise ValueError(f"the green threshold must be above 0, got {self.green_threshold}")


DEFAULT_VISIBILITY = VisibilityConfig()  # frozen: a shared default, never changed


@dataclass(frozen=True)
class RowEvidence:
    green: float  # mean excess green of the band (nan: out of view)
    pixels: int  # band samples inside the frame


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
    x, lat, z = np.meshgrid(
        np.linspace(*forward_m, samples),
        lateral_m + np.linspace(-LATERAL_M, LATERAL_M, LATERAL_SAMPLES),
        np.linspace(0.0, HEIGHT_M, HEIGHT_SAMPLES),
        indexing="ij",
    )
    pts = np.stack([x.ravel(), lat.ravel(), z.ravel()], axis=1)
    px = camera.project(pose.to_camera(pts))
    px = px[np.isfinite(px).all(axis=1)]
    px = px[camera.contains(px)]
    ij = np.rint(px).astype(np.int64)
    ij[:, 0] = np.clip(ij[:, 0], 0, camera.width - 1)
    ij[:, 1] = np.clip(ij[:, 1], 0, camera.height - 1)
    return ij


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
    """The green on the (left, right) row lines where perception puts them."""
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
    out = []
    for lateral in (d * config.lane_width_m, -(1.0 - d) * config.lane_width_m):
        ij = band_pixels(cam, pose, lateral)
        out.append(RowEvidence(_green(image_bgr, ij), len(ij)))
    return out[0], out[1]


def visibility_from(evidence: RowEvidence, config: VisibilityConfig = DEFAULT_VISIBILITY) -> float:
    """One row's visibility in [0, 1]: ½ at the green threshold; 0 when the band is out of
    view."""
    if not math.isfinite(evidence.green):
        return 0.0
    return float(min(max(0.5 * evidence.green / config.green_threshold, 0.0), 1.0))


def visibility_from_sigma(sigma_ratio: float | None) -> tuple[float, float] | None:
    """Both rows' visibility under a closed canopy, from the network's σ of d (None: the
    network has no σ)."""
    if sigma_ratio is None or not math.isfinite(sigma_ratio):
        return None
    v = 1.0 if sigma_ratio <= 0 else min(1.0, 0.5 * CANOPY_SIGMA_RATIO / sigma_ratio)
    return v, v


class CanopySigmaReference:
    """One row's closed-canopy σ_d level: judges a result's σ against ``CANOPY_SIGMA_RISE``
    times the median of the last ``CANOPY_REFERENCE_RESULTS`` closed-canopy results that
    joined it, never below ``CANOPY_SIGMA_RATIO`` nor above ``CANOPY_SIGMA_CEILING``, so a
    weedy field's higher σ is not a gap while a jump from the field's own level still is.
    Only results under the floor join (and only those the agent offers: not while a row is
    held lost): results between the floor and the bar never lift the bar that judges them.
    Under a closed canopy one missing row barely moves σ, so such results do join; the
    ceiling bounds what they can do."""

    def __init__(
        self,
        results: int = CANOPY_REFERENCE_RESULTS,
        min_results: int = CANOPY_REFERENCE_MIN_RESULTS,
        rise: float = CANOPY_SIGMA_RISE,
    ) -> None:
        if not (1 <= min_results <= results) or not rise >= 1.0:
            raise ValueError(
                "the canopy σ reference needs 1 ≤ min_results ≤ results and a rise ≥ 1, got "
                f"{min_results}, {results} and {rise}"
            )
        self._recent: deque[float] = deque(maxlen=results)
        self._min_results = min_results
        self._rise = rise

    def threshold(self) -> float:
        """The σ of d from which both rows count as not seen now."""
        if len(self._recent) < self._min_results:
            return CANOPY_SIGMA_RATIO
        level = self._rise * float(np.median(self._recent))
        return min(CANOPY_SIGMA_CEILING, max(CANOPY_SIGMA_RATIO, level))

    def judge(
        self, visibility: tuple[float, float], sigma_ratio: float | None, learn: bool = True
    ) -> tuple[float, float]:
        """A closed-canopy result's (left, right) visibility, which perception judged from
        ``sigma_ratio`` against CANOPY_SIGMA_RATIO, judged against ``threshold()`` instead
        (scaled by their ratio, capped at 1). With ``learn``, a result perception saw both
        rows in at the floor (σ under it) joins the reference after it is judged: with every
        result judged seen joining, a row whose left row was missing for metres raised its
        own bar until both rows gone passed as seen, and the robot left its lane
        (soybean-mid-long-gaps, commit 5a6632b)."""
        scale = self.threshold() / CANOPY_SIGMA_RATIO
        v = (min(1.0, visibility[0] * scale), min(1.0, visibility[1] * scale))
        if (
            learn
            and sigma_ratio is not None
            and math.isfinite(sigma_ratio)
            and seen(min(visibility))
        ):
            self._recent.append(sigma_ratio)
        return v


def row_view(
    image_bgr: NDArray[np.uint8],
    heading_deg: float,
    distance_ratio: float,
    geometry: CameraGeometry,
    config: VisibilityConfig = DEFAULT_VISIBILITY,
    tilt_deg: tuple[float, float] = (0.0, 0.0),
    sigma_ratio: float | None = None,
) -> tuple[tuple[float, float] | None, bool]:
    """(``row_visibility``'s answer, whether the canopy was closed over the frame): under a
    closed canopy a missing row is found only from σ, late, and never one row alone."""
    if image_bgr.ndim == 3 and canopy_closed(image_bgr):
        return visibility_from_sigma(sigma_ratio), True
    left, right = row_evidence(image_bgr, heading_deg, distance_ratio, geometry, config, tilt_deg)
    return (visibility_from(left, config), visibility_from(right, config)), False


def row_visibility(
    image_bgr: NDArray[np.uint8],
    heading_deg: float,
    distance_ratio: float,
    geometry: CameraGeometry,
    config: VisibilityConfig = DEFAULT_VISIBILITY,
    tilt_deg: tuple[float, float] = (0.0, 0.0),
    sigma_ratio: float | None = None,
) -> tuple[float, float] | None:
    """(left, right) visibility in [0, 1] of the rows where perception puts them; under a
    closed canopy, from ``sigma_ratio`` (the network's σ of d) instead (the module's notes)."""
    return row_view(
        image_bgr, heading_deg, distance_ratio, geometry, config, tilt_deg, sigma_ratio
    )[0]
