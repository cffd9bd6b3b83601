"""Row keypoints: what the keypoint model family predicts, and φ, d decoded from them by geometry.

The network of the keypoint family does not predict heading φ and ratio d; it predicts three
image points (pixels of the image it sees, x right, y down, pixel centres at integers):

- the rows' vanishing point (where the two lane rows meet at infinity);
- where the left lane row meets the bottom edge of the frame (y = height − 0.5);
- where the right lane row meets it.

A point may lie outside the frame (a row close to the camera leaves through the side first:
its bottom crossing is then beyond the image's left or right edge). φ and d come from these
points through ``cropfollow.rows``' four steps: the two row lines run from the vanishing point
through each bottom point, the horizon is the robot's own attitude (the camera's mount roll
and pitch from its calibration, plus the IMU's tilt where the robot has one) and the camera's
intrinsics are its calibration. So a robot with a new camera mount needs a calibration, not new
training data: the network learns where rows are in the image, the geometry knows the camera.

Lens distortion: the points are where they appear in the (distorted) image; decoding first
undistorts them with the calibration's coefficients (``Camera.undistort_px``), so the row lines
are straight. The bottom points are where the distorted row curves cross the bottom edge.

σ of φ and d propagates from the keypoints' σ (independent per coordinate) through the
decoding's Jacobian, found by central differences.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cropfollow.camera import Camera, CameraPose, cross3, line_through
from cropfollow.rows import (
    Annotation,
    AnnotationError,
    horizon_from_gravity,
    steps_from_lines,
)

FloatArray = NDArray[np.float64]

# Order of the six coordinates everywhere (labels, network outputs, σ): the vanishing point,
# then the left and the right row's bottom crossing, each (x, y) in pixels.
KEYPOINT_COORDS = ("vp_x", "vp_y", "left_x", "left_y", "right_x", "right_y")
# The keypoint network's output names (pixels of its input) and of their σ.
KEYPOINT_OUTPUTS = tuple(f"{c}_px" for c in KEYPOINT_COORDS)
KEYPOINT_SIGMA_OUTPUTS = tuple(f"{c}_sigma_px" for c in KEYPOINT_COORDS)
# The Jacobian's step: a quarter pixel is far above float error and far below the network's
# keypoint error, so the finite difference measures the local slope of the decoding.
JACOBIAN_STEP_PX = 0.25
# Where the bottom crossing of a distorted row is searched: pinhole points from just below
# the vanishing point to this many frame heights below it along the row line.
_BOTTOM_SEARCH_HEIGHTS = 6.0
_BOTTOM_SEARCH_SAMPLES = 400


class KeypointError(ValueError):
    """Keypoints that give no φ and d (rows on the wrong side, parallel, ...); says which."""


@dataclass(frozen=True)
class RowDecoding:
    """φ (degrees), d, and their σ when the keypoints' σ were given."""

    heading_deg: float
    distance_ratio: float
    heading_sigma_deg: float | None = None
    distance_ratio_sigma: float | None = None


def bottom_row_y(camera: Camera) -> float:
    """The image row of the frame's bottom edge, where the bottom keypoints lie."""
    return camera.height - 0.5


def down_from_attitude(roll_deg: float, pitch_deg: float) -> FloatArray:
    """Gravity in the camera frame for a camera rolled by roll_deg and pitched down pitch_deg
    relative to the ground (``cropfollow.camera.CameraPose`` conventions)."""
    return CameraPose(1.0, roll_deg, pitch_deg).down_in_camera()


def _distorted(camera: Camera) -> bool:
    return camera.has_distortion


def keypoints_from_lines(
    left_px: ArrayLike, right_px: ArrayLike, camera: Camera
) -> NDArray[np.float64]:
    """The six keypoint coordinates from the two row lines (homogeneous, pinhole pixels)."""
    left = np.asarray(left_px, dtype=float)
    right = np.asarray(right_px, dtype=float)
    vp = cross3(left, right)
    if abs(vp[2]) < 1e-12 * max(float(np.linalg.norm(vp)), 1e-300):
        raise KeypointError("the row lines are parallel in the image: no vanishing point")
    vp_px = vp[:2] / vp[2]
    y_b = bottom_row_y(camera)
    out = [vp_px]
    for name, (a, b, c) in (("left", left), ("right", right)):
        if abs(a) < 1e-12:
            raise KeypointError(f"the {name} row line is horizontal: it has no bottom crossing")
        if not _distorted(camera):
            out.append(np.array([-(b * y_b + c) / a, y_b]))
            continue
        out.append(_distorted_bottom_crossing(vp_px, np.array([a, b, c]), camera))
    pts = np.concatenate(out)
    if _distorted(camera):
        pts[:2] = camera.distort_px(pts[None, :2])[0]
    return pts


def _distorted_bottom_crossing(vp_px: FloatArray, line: FloatArray, camera: Camera) -> FloatArray:
    """Where the distorted image of a pinhole row line crosses the bottom edge."""
    a, b, c = line
    ys = vp_px[1] + np.linspace(1.0, _BOTTOM_SEARCH_HEIGHTS * camera.height, _BOTTOM_SEARCH_SAMPLES)
    xs = -(b * ys + c) / a
    dist = camera.distort_px(np.column_stack([xs, ys]))
    y_b = bottom_row_y(camera)
    above = dist[:, 1] - y_b
    cross = np.nonzero((above[:-1] < 0) & (above[1:] >= 0))[0]
    if len(cross) == 0:
        raise KeypointError("the row does not reach the bottom edge of the distorted image")
    i = int(cross[0])
    t = -above[i] / (above[i + 1] - above[i])
    return dist[i] + t * (dist[i + 1] - dist[i])


def keypoints_from_annotation(annotation: Annotation, camera: Camera) -> NDArray[np.float64]:
    """The keypoints of an annotated frame: its row lines are pinhole lines of ``camera``."""
    if tuple(annotation.image_size) != (camera.width, camera.height):
        raise KeypointError(
            f"image_size {annotation.image_size[0]}x{annotation.image_size[1]} does not match "
            f"the camera's {camera.width}x{camera.height}"
        )
    return keypoints_from_lines(
        line_through(*annotation.left_row), line_through(*annotation.right_row), camera
    )


def scale_keypoints(points: ArrayLike, camera: Camera, width: int, height: int) -> FloatArray:
    """Keypoints of ``camera``'s image in the same image resized to width x height (the
    resize convention of ``Camera.resized``: x' = (x + 0.5)·sx − 0.5)."""
    p = np.array(points, dtype=float).reshape(-1, 2)
    sx, sy = width / camera.width, height / camera.height
    p[:, 0] = (p[:, 0] + 0.5) * sx - 0.5
    p[:, 1] = (p[:, 1] + 0.5) * sy - 0.5
    return p.reshape(-1)


def decode(
    points: Sequence[float] | FloatArray, camera: Camera, down_cam: ArrayLike
) -> RowDecoding:
    """φ and d from the six keypoint coordinates, the camera and gravity in the camera frame."""
    p = np.asarray(points, dtype=float).reshape(3, 2)
    if not np.all(np.isfinite(p)):
        raise KeypointError("the keypoints are not finite numbers")
    if _distorted(camera):
        p = camera.undistort_px(p)
    vp, lb, rb = p
    if abs(lb[1] - vp[1]) < 1e-6 or abs(rb[1] - vp[1]) < 1e-6:
        raise KeypointError("a bottom keypoint lies level with the vanishing point")
    left = line_through(tuple(vp), tuple(lb))
    right = line_through(tuple(vp), tuple(rb))
    horizon = horizon_from_gravity(down_cam, camera)
    try:
        label = steps_from_lines(horizon, left, right, camera).label
    except AnnotationError as exc:
        raise KeypointError(str(exc)) from exc
    if not (math.isfinite(label.heading_deg) and math.isfinite(label.distance_ratio)):
        raise KeypointError("the keypoints give non-finite φ or d")
    return RowDecoding(label.heading_deg, label.distance_ratio)


def decode_with_sigma(
    points: Sequence[float] | FloatArray,
    sigma_px: Sequence[float] | FloatArray,
    camera: Camera,
    down_cam: ArrayLike,
) -> RowDecoding:
    """``decode`` plus σ of φ and d: J diag(σ²) Jᵀ with J by central differences.

    A coordinate whose nudge makes the decoding fail (a row line turned past the camera)
    counts as an unbounded slope: σ is then infinite, which the robot reads as blind.
    """
    p = np.asarray(points, dtype=float).reshape(-1)
    s = np.asarray(sigma_px, dtype=float).reshape(-1)
    if p.shape != (6,) or s.shape != (6,):
        raise KeypointError("keypoints and their σ are six numbers each")
    centre = decode(p, camera, down_cam)
    var_h = var_d = 0.0
    for i in range(6):
        step = np.zeros(6)
        step[i] = JACOBIAN_STEP_PX
        try:
            hi = decode(p + step, camera, down_cam)
            lo = decode(p - step, camera, down_cam)
        except KeypointError:
            return RowDecoding(centre.heading_deg, centre.distance_ratio, math.inf, math.inf)
        jh = (hi.heading_deg - lo.heading_deg) / (2 * JACOBIAN_STEP_PX)
        jd = (hi.distance_ratio - lo.distance_ratio) / (2 * JACOBIAN_STEP_PX)
        var_h += (jh * s[i]) ** 2
        var_d += (jd * s[i]) ** 2
    return RowDecoding(
        centre.heading_deg, centre.distance_ratio, math.sqrt(var_h), math.sqrt(var_d)
    )


def mirror_keypoints(points: ArrayLike, width: int) -> FloatArray:
    """The keypoints of the horizontally flipped image: x → width − 1 − x, left ↔ right."""
    p = np.array(points, dtype=float).reshape(-1, 3, 2)
    p[..., 0] = (width - 1) - p[..., 0]
    p = p[:, [0, 2, 1]]
    return p.reshape(np.shape(points))


# Reported for keypoints that do not decode (rows on the wrong side of the camera, a nudge
# past a row line): φ 0 and d ½ with σ far beyond any real error, so that the estimator does
# not move on it and safety reads the robot as blind. Finite, since an EKF takes σ² as R.
BLIND_HEADING_SIGMA_DEG = 90.0
BLIND_DISTANCE_SIGMA = 1.0


@dataclass(frozen=True)
class CameraGeometry:
    """What decoding needs from a robot: its camera's calibration (any resolution of the same
    field of view: frames are resized whole to the network's input) and the camera's roll and
    pitch relative to the ground (the mount's, from calibration; an IMU may add the tilt)."""

    camera: Camera
    roll_deg: float = 0.0
    pitch_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("roll_deg", "pitch_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and -45.0 <= v <= 45.0):
                raise ValueError(
                    f"camera mount {name} must be a number of degrees in −45…45, got {v}"
                )

    def decode(
        self,
        points: Sequence[float] | FloatArray,
        sigma_px: Sequence[float] | FloatArray,
        input_width: int,
        input_height: int,
        tilt_deg: tuple[float, float] = (0.0, 0.0),
    ) -> RowDecoding:
        """φ, d and σ from a keypoint network's outputs in input pixels; ``tilt_deg`` (roll,
        pitch) is the robot's own tilt on top of the mount. Keypoints that do not decode give
        the blind result (φ 0, d ½, σ ``BLIND_*``)."""
        cam = self.camera.resized(input_width, input_height)
        down = down_from_attitude(self.roll_deg + tilt_deg[0], self.pitch_deg + tilt_deg[1])
        try:
            r = decode_with_sigma(points, sigma_px, cam, down)
        except KeypointError:
            return RowDecoding(0.0, 0.5, BLIND_HEADING_SIGMA_DEG, BLIND_DISTANCE_SIGMA)
        hs, ds = r.heading_sigma_deg, r.distance_ratio_sigma
        if hs is None or ds is None or not (math.isfinite(hs) and math.isfinite(ds)):
            return RowDecoding(0.0, 0.5, BLIND_HEADING_SIGMA_DEG, BLIND_DISTANCE_SIGMA)
        return RowDecoding(
            r.heading_deg,
            r.distance_ratio,
            min(hs, BLIND_HEADING_SIGMA_DEG),
            min(ds, BLIND_DISTANCE_SIGMA),
        )
