"""Ground truthing: annotated image lines → roll, pitch, heading φ and ratio d, and back.

The paper (supplementary, "Ground Truthing") labels a frame in four steps, rotating the image
and its annotated lines about the camera centre between steps with H = K R K⁻¹:

1. Roll. The horizon is the vanishing line of the ground. Its plane through the camera
   centre has the ground normal n = Kᵀ l_h (l_h the horizon in pixels) as normal. With the
   camera pitched down by θ and rolled by α, n ∝ (sin α cos θ, cos α cos θ, sin θ), so the
   horizon in normalised coordinates is x sin α cos θ + y cos α cos θ + sin θ = 0. Its
   slope there is −tan α, which gives α = −atan(slope_px · fx / fy). (The paper writes
   h' = −1/tan α: that is the slope of the horizon's normal, not of the horizon.) Undo it
   with R = Rz(α).
2. Pitch. After roll correction the horizon is the row y_h = cy − fy tan θ, so
   θ = atan((cy − y_h) / fy), pitch down positive (the paper's θ has the opposite sign).
   Undo it with R = Rx(−θ).
3. Heading. The rows run along (sin φ, 0, cos φ) in the level frame; their vanishing point
   lies at x_v = cx + fx tan φ, so φ = atan((x_v − cx) / fx). Undo it with R = Ry(−φ).
4. Ratio. The rows now run along the optical axis, on the ground one camera height h below:
   the left row projects to x_n = −(d_L / h)·y_n, the right one to x_n = (d_R / h)·y_n, both
   through the vanishing point at x_n = 0. At any image row the x-intercepts l_x < 0 < r_x
   relative to the vanishing point give d = d_L / (d_L + d_R) = −l_x / (r_x − l_x),
   whatever h is.

Late in the season the horizon is hidden; the annotator marks vertical stalks instead. Their
vanishing point is the direction of gravity, n itself, found as the least-squares null
vector of the stalks' interpretation planes (each plane's unit normal weighted by its
segment's length in pixels, since a longer segment fixes its plane better). The horizon is
then the line Kᵀ⁻¹ n; the paper's v_x x + v_y y + f² = 0 is the same line for fx = fy.

Everything runs through K and K⁻¹, so fx ≠ fy (a resized frame) is handled throughout.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from cropfollow.camera import (
    Camera,
    CameraPose,
    FloatArray,
    cross3,
    line_through,
    normalize_line,
    rotation_homography,
    rotation_x,
    rotation_y,
    rotation_z,
    warp_line,
)

# Largest angle (as seen from the camera) between the rows' vanishing point and the horizon
# that is still read as annotation noise; beyond it the horizon or a row line is mislabelled.
MAX_VANISHING_POINT_OFFSET_DEG = 3.0  # 1 px endpoint noise gives < 1° (see the closing note)
# Stalks fix the pitch loosely (1 px noise: up to ~14° off), so their check is looser.
MAX_VANISHING_POINT_OFFSET_STALKS_DEG = 20.0
# Two image lines closer than this to parallel (sine of the angle between their
# interpretation planes' line of intersection and the image plane) have no usable crossing.
_PARALLEL_TOL = 1e-9

StalkHorizon = Literal["through-vanishing-point", "paper"]
STALK_HORIZONS = ("through-vanishing-point", "paper")

Point = tuple[float, float]
Segment = tuple[Point, Point]

ANNOTATION_KEYS = ("image", "image_size", "horizon", "left_row", "right_row", "stalks")


class AnnotationError(ValueError):
    """An annotation that cannot be labelled; the message says what is wrong and how to fix it."""


@dataclass(frozen=True)
class RowLabel:
    """What the perception model learns, plus the camera attitude found on the way."""

    heading_deg: float
    distance_ratio: float
    roll_deg: float
    pitch_deg: float


@dataclass(frozen=True)
class Annotation:
    """One annotated frame, in pixels (x right, y down, origin at the top-left pixel)."""

    image: str
    image_size: tuple[int, int]
    left_row: Segment
    right_row: Segment
    horizon: Segment | None = None
    stalks: tuple[Segment, ...] = field(default_factory=tuple)

    @classmethod
    def from_dict(cls, data: Any) -> Annotation:
        """Validate a parsed JSON object; raise AnnotationError naming the key that is wrong."""
        if not isinstance(data, dict):
            raise AnnotationError(
                f"an annotation is a JSON object with keys {', '.join(ANNOTATION_KEYS)}; "
                f"got {type(data).__name__}"
            )
        required = ("image", "image_size", "horizon", "left_row", "right_row")
        missing = [k for k in required if k not in data]
        if missing:
            raise AnnotationError(
                f"missing key(s) {', '.join(repr(k) for k in missing)}; an annotation needs "
                f"{', '.join(required)} (horizon may be null), and stalks when horizon is null"
            )
        unknown = sorted(set(data) - set(ANNOTATION_KEYS))
        if unknown:
            raise AnnotationError(
                f"unknown key(s) {', '.join(repr(k) for k in unknown)}; "
                f"allowed keys are {', '.join(ANNOTATION_KEYS)}"
            )
        image = data["image"]
        if not isinstance(image, str) or not image:
            raise AnnotationError(f"'image' must be the image's file name, got {image!r}")
        size = _image_size(data["image_size"])
        horizon = None if data["horizon"] is None else _segment(data["horizon"], "horizon", size)
        left = _segment(data["left_row"], "left_row", size)
        right = _segment(data["right_row"], "right_row", size)
        raw_stalks = data.get("stalks", [])
        if raw_stalks is None:
            raw_stalks = []
        if not isinstance(raw_stalks, list):
            raise AnnotationError(
                f"'stalks' must be a list of lines [[x1, y1], [x2, y2]], got {type(raw_stalks).__name__}"
            )
        stalks = tuple(_segment(s, f"stalks[{i}]", size) for i, s in enumerate(raw_stalks))
        if horizon is None and len(stalks) < 2:
            raise AnnotationError(
                f"the horizon is null and only {len(stalks)} stalk line(s) are given; "
                "annotate the horizon, or at least two vertical stalks so that it can be found"
            )
        return cls(image, size, left, right, horizon, stalks)

    def to_dict(self) -> dict[str, Any]:
        def seg(s: Segment) -> list[list[float]]:
            return [[float(s[0][0]), float(s[0][1])], [float(s[1][0]), float(s[1][1])]]

        return {
            "image": self.image,
            "image_size": [self.image_size[0], self.image_size[1]],
            "horizon": None if self.horizon is None else seg(self.horizon),
            "left_row": seg(self.left_row),
            "right_row": seg(self.right_row),
            "stalks": [seg(s) for s in self.stalks],
        }


def _image_size(value: Any) -> tuple[int, int]:
    ok = (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
    )
    if not ok:
        raise AnnotationError(
            f"'image_size' must be [width, height] in whole pixels, got {value!r}"
        )
    return int(value[0]), int(value[1])


def _segment(value: Any, name: str, size: tuple[int, int]) -> Segment:
    ok = (
        isinstance(value, list | tuple)
        and len(value) == 2
        and all(
            isinstance(p, list | tuple)
            and len(p) == 2
            and all(isinstance(c, int | float) and not isinstance(c, bool) for c in p)
            for p in value
        )
    )
    if not ok:
        raise AnnotationError(f"{name!r} must be a line [[x1, y1], [x2, y2]], got {value!r}")
    (x1, y1), (x2, y2) = ((float(p[0]), float(p[1])) for p in value)
    if not all(math.isfinite(c) for c in (x1, y1, x2, y2)):
        raise AnnotationError(f"{name!r} has a coordinate that is not a finite number: {value!r}")
    width, height = size
    for x, y in ((x1, y1), (x2, y2)):
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise AnnotationError(
                f"{name!r} point ({x:g}, {y:g}) lies outside image_size {width}x{height} "
                f"(x must be in [-0.5, {width - 0.5:g}], y in [-0.5, {height - 0.5:g}])"
            )
    if math.hypot(x2 - x1, y2 - y1) < 1e-6:
        raise AnnotationError(
            f"{name!r}: its two points coincide at ({x1:g}, {y1:g}); a line needs two distinct points"
        )
    return (x1, y1), (x2, y2)


# -- the four steps --------------------------------------------------------------------------


def ground_normal_from_horizon(horizon_px: ArrayLike, camera: Camera) -> FloatArray:
    """The down direction in the camera frame from the horizon line (homogeneous, pixels)."""
    n = camera.K.T @ np.asarray(horizon_px, dtype=float)
    n = n / np.linalg.norm(n)
    return n if n[1] > 0 else -n


def gravity_from_stalks(
    stalks: Sequence[Segment], camera: Camera, on_horizon: ArrayLike | None = None
) -> FloatArray:
    """Least-squares vanishing direction of vertical stalk lines: the down direction.

    Each stalk's interpretation plane (through the camera centre and the segment) contains
    the vertical; the vertical is the unit vector v minimising Σ (L_i · n_iᵀ v)², with n_i the
    plane's unit normal and L_i the segment's length in pixels. Parallel stalks in the image
    (a level camera) are handled: their vanishing point is at infinity, v_z = 0.

    ``on_horizon`` (a direction in the camera frame, e.g. the rows' vanishing direction)
    constrains v ⟂ it: the horizon then passes through that vanishing point.
    """
    if len(stalks) < 2:
        raise AnnotationError(
            f"need at least two stalk lines to find the vertical, got {len(stalks)}"
        )
    rows = []
    for p, q in stalks:
        n = camera.K.T @ line_through(p, q)
        rows.append(n / np.linalg.norm(n) * math.hypot(q[0] - p[0], q[1] - p[1]))
    a = np.asarray(rows)
    basis = np.eye(3)
    if on_horizon is not None:
        # Orthonormal basis of the plane ⟂ on_horizon; search v = basis @ c there.
        u = np.asarray(on_horizon, dtype=float)
        basis = np.linalg.svd(u.reshape(1, 3) / np.linalg.norm(u))[2][1:].T
    _, singular, vt = np.linalg.svd(a @ basis)
    if on_horizon is None and singular[1] < 1e-9 * max(singular[0], 1e-300):
        raise AnnotationError(
            "the stalk lines all lie on one image line, so they do not fix the vertical; "
            "annotate stalks at different places across the image"
        )
    v = basis @ vt[-1]
    v = v / np.linalg.norm(v)
    return v if v[1] > 0 else -v


def horizon_from_gravity(down_cam: ArrayLike, camera: Camera) -> FloatArray:
    """The horizon (homogeneous, pixels) of the ground whose down direction is given."""
    return normalize_line(camera.K_inv.T @ np.asarray(down_cam, dtype=float))


def roll_from_horizon(horizon_px: ArrayLike, camera: Camera) -> float:
    """Step 1: the camera roll α in radians, from the horizon's slope (fx ≠ fy aware)."""
    n = ground_normal_from_horizon(horizon_px, camera)
    return math.atan2(n[0], n[1])


def pitch_from_level_horizon(horizon_px: ArrayLike, camera: Camera) -> float:
    """Step 2: the pitch θ in radians (down positive) from a roll-corrected horizon."""
    a, b, c = np.asarray(horizon_px, dtype=float)
    if abs(b) < 1e-12:
        raise AnnotationError("the horizon is vertical in the image; check the horizon annotation")
    # a·x + b·y + c = 0 at the principal column gives its image row y_h.
    y_h = -(a * camera.cx + c) / b
    return math.atan2(camera.cy - y_h, camera.fy)


def vanishing_point(left_px: ArrayLike, right_px: ArrayLike, camera: Camera) -> FloatArray:
    """The rows' vanishing direction (unit, camera frame, Z > 0) from their image lines."""
    v = cross3(camera.K.T @ np.asarray(left_px, dtype=float), camera.K.T @ np.asarray(right_px))
    norm = np.linalg.norm(v)
    if norm == 0.0 or abs(v[2]) / norm < _PARALLEL_TOL:
        raise AnnotationError(
            "the left and right row lines are parallel in the image, so they have no vanishing "
            "point; each row line must follow its row towards the horizon"
        )
    v = v / norm
    return v if v[2] > 0 else -v


def heading_from_vanishing_point(vp_dir: ArrayLike) -> float:
    """Step 3: heading φ in radians from the rows' vanishing direction after roll and pitch."""
    v = np.asarray(vp_dir, dtype=float)
    return math.atan2(v[0], v[2])


def ratio_from_rows(left_px: ArrayLike, right_px: ArrayLike, camera: Camera) -> float:
    """Step 4: d = d_L / (d_L + d_R) from the row lines after roll, pitch and heading correction.

    The x-intercepts are taken relative to the vanishing point's column, one focal length
    below the vanishing point (any row below it gives the same ratio).
    """
    left_n = camera.K.T @ np.asarray(left_px, dtype=float)
    right_n = camera.K.T @ np.asarray(right_px, dtype=float)
    vp = cross3(left_n, right_n)
    vp_x, vp_y = vp[0] / vp[2], vp[1] / vp[2]
    y_eval = vp_y + 1.0
    intercepts = []
    for name, (a, b, c) in (("left_row", left_n), ("right_row", right_n)):
        if abs(a) < 1e-12:
            raise AnnotationError(
                f"{name} is horizontal once the camera is levelled; a row line must run from "
                "the bottom of the image towards the horizon"
            )
        intercepts.append(-(b * y_eval + c) / a - vp_x)
    l_x, r_x = intercepts
    if not (l_x < 0.0 < r_x):
        side = "left" if l_x >= 0.0 else "right"
        raise AnnotationError(
            f"the {side} row line is on the wrong side of the camera centre; check that "
            "left_row and right_row are not swapped and that each follows the ground line"
        )
    return -l_x / (r_x - l_x)


@dataclass(frozen=True)
class GroundTruthSteps:
    """The label and the rotations that produced it, for figures and diagnostics.

    ``horizon_px`` is the horizon used (annotated or found from stalks) in the original image;
    the homographies map the image after the previous step to the image after this one.
    """

    label: RowLabel
    horizon_px: FloatArray
    h_roll: FloatArray
    h_pitch: FloatArray
    h_heading: FloatArray


def label_from_annotation(
    annotation: Annotation | dict[str, Any],
    camera: Camera,
    max_vp_offset_deg: float = MAX_VANISHING_POINT_OFFSET_DEG,
    max_vp_offset_stalks_deg: float = MAX_VANISHING_POINT_OFFSET_STALKS_DEG,
    stalk_horizon: StalkHorizon = "through-vanishing-point",
) -> RowLabel:
    """Heading φ, ratio d, roll and pitch of one annotated frame (DESIGN.md conventions)."""
    return ground_truth_steps(
        annotation, camera, max_vp_offset_deg, max_vp_offset_stalks_deg, stalk_horizon
    ).label


def ground_truth_steps(
    annotation: Annotation | dict[str, Any],
    camera: Camera,
    max_vp_offset_deg: float = MAX_VANISHING_POINT_OFFSET_DEG,
    max_vp_offset_stalks_deg: float = MAX_VANISHING_POINT_OFFSET_STALKS_DEG,
    stalk_horizon: StalkHorizon = "through-vanishing-point",
) -> GroundTruthSteps:
    """The paper's four steps on one annotation (see the module docstring).

    Ground lines vanish on the horizon, so the rows' vanishing point must lie on it: more
    than ``max_vp_offset_deg`` off an annotated horizon (``max_vp_offset_stalks_deg`` off one
    found from stalks, which fix the pitch far more loosely) means a mislabelled line. In
    stalk mode the horizon is then found through the rows' vanishing point: the stalks fix
    its slope (the roll) well but its height (the pitch) poorly, and the rows fix the height.
    ``stalk_horizon="paper"`` uses the stalks alone, as the paper does (for comparison).
    """
    ann = annotation if isinstance(annotation, Annotation) else Annotation.from_dict(annotation)
    if tuple(ann.image_size) != (camera.width, camera.height):
        raise AnnotationError(
            f"image_size {ann.image_size[0]}x{ann.image_size[1]} does not match the camera's "
            f"{camera.width}x{camera.height}; use the camera file calibrated for this image size"
        )
    left = line_through(*ann.left_row)
    right = line_through(*ann.right_row)
    vp = vanishing_point(left, right, camera)
    if ann.horizon is not None:
        down = ground_normal_from_horizon(line_through(*ann.horizon), camera)
        _check_on_horizon(vp, down, max_vp_offset_deg, "annotated horizon")
    else:
        down = gravity_from_stalks(ann.stalks, camera)
        _check_on_horizon(vp, down, max_vp_offset_stalks_deg, "horizon found from the stalks")
        if stalk_horizon == "through-vanishing-point":
            down = gravity_from_stalks(ann.stalks, camera, on_horizon=vp)
        elif stalk_horizon != "paper":
            raise ValueError(
                f"stalk_horizon must be one of {STALK_HORIZONS}, got {stalk_horizon!r}"
            )
    return steps_from_lines(horizon_from_gravity(down, camera), left, right, camera)


def steps_from_lines(
    horizon_px: FloatArray, left_px: FloatArray, right_px: FloatArray, camera: Camera
) -> GroundTruthSteps:
    """Steps 1–4 on a horizon and two row lines (homogeneous, pixels), without the check that
    the rows vanish on the horizon: the keypoint model's decoding (``cropfollow.keypoints``)
    takes the horizon from the robot's attitude and its row lines from the network."""
    horizon, left, right = horizon_px, left_px, right_px

    # Step 1: roll.
    roll = roll_from_horizon(horizon, camera)
    h_roll = rotation_homography(camera, rotation_z(roll))
    horizon, left, right = (warp_line(h_roll, x) for x in (horizon, left, right))

    # Step 2: pitch.
    pitch = pitch_from_level_horizon(horizon, camera)
    h_pitch = rotation_homography(camera, rotation_x(-pitch))
    left, right = (warp_line(h_pitch, x) for x in (left, right))

    # Step 3: heading.
    heading = heading_from_vanishing_point(vanishing_point(left, right, camera))
    h_heading = rotation_homography(camera, rotation_y(-heading))
    left, right = (warp_line(h_heading, x) for x in (left, right))

    # Step 4: ratio.
    ratio = ratio_from_rows(left, right, camera)
    label = RowLabel(
        heading_deg=math.degrees(heading),
        distance_ratio=ratio,
        roll_deg=math.degrees(roll),
        pitch_deg=math.degrees(pitch),
    )
    return GroundTruthSteps(label, horizon_px, h_roll, h_pitch, h_heading)


def _check_on_horizon(vp: FloatArray, down: FloatArray, max_deg: float, what: str) -> None:
    """Refuse a rows' vanishing point that lies more than ``max_deg`` off the horizon."""
    offset_deg = math.degrees(math.asin(float(np.clip(vp @ down, -1.0, 1.0))))
    if abs(offset_deg) > max_deg:
        where = "below" if offset_deg > 0 else "above"
        raise AnnotationError(
            f"the rows' vanishing point lies {abs(offset_deg):.1f}° {where} the {what} "
            f"(at most {max_deg:g}° is annotation noise); ground lines vanish on the horizon, "
            "so the horizon, a stalk or a row line is mislabelled"
        )


def undistort_annotation(annotation: Annotation, camera: Camera) -> Annotation:
    """An annotation drawn on a lens's recorded image, in the camera's pinhole pixels.

    A person annotates the frame as the lens recorded it; the four steps need pinhole
    (undistorted) lines, so every annotated point is undistorted with the calibration
    (``Camera.undistort_px``). A straight segment along a row that the lens curves is taken
    by its endpoints: annotate rows with short segments near where they matter on strongly
    distorting lenses. Without distortion the annotation comes back as it is.
    """
    if not camera.has_distortion:
        return annotation

    def seg(s: Segment) -> Segment:
        (x1, y1), (x2, y2) = camera.undistort_px([s[0], s[1]])
        if not np.all(np.isfinite([x1, y1, x2, y2])):
            raise AnnotationError(
                "an annotated point lies where the lens calibration folds back (beyond its "
                "valid radius); check the camera's distortion coefficients"
            )
        return ((float(x1), float(y1)), (float(x2), float(y2)))

    return Annotation(
        image=annotation.image,
        image_size=annotation.image_size,
        left_row=seg(annotation.left_row),
        right_row=seg(annotation.right_row),
        horizon=None if annotation.horizon is None else seg(annotation.horizon),
        stalks=tuple(seg(s) for s in annotation.stalks),
    )


# -- the forward model -----------------------------------------------------------------------

# Near clipping depth: a ground point closer than this to the camera plane is not drawn.
_NEAR_DEPTH_M = 0.05
# Default stalk geometry for the forward model.
DEFAULT_STALK_HEIGHT_M = 1.2  # a late-season corn stalk to the lowest leaves, roughly
DEFAULT_STALK_DISTANCES_M = (1.0, 1.6, 2.4, 3.5, 5.0)  # ahead of the camera, along each row
MIN_SEGMENT_PX = 6.0  # shorter visible pieces are not annotated


def annotation_from_pose(
    camera: Camera,
    pose: CameraPose,
    lane_width_m: float,
    distance_ratio: float = 0.5,
    *,
    image: str = "synthetic.png",
    horizon_visible: bool = True,
    stalk_distances_m: Sequence[float] = DEFAULT_STALK_DISTANCES_M,
    stalk_height_m: float = DEFAULT_STALK_HEIGHT_M,
    row_far_m: float = 1.0e4,
) -> Annotation:
    """The annotation a careful person would draw on the frame a camera at ``pose`` sees.

    The camera stands ``distance_ratio · lane_width_m`` right of the left row. Row lines run
    from where the ground line enters the image to ``row_far_m`` ahead (by default, in effect
    the vanishing point); the horizon is the whole visible horizon (None when
    ``horizon_visible`` is false or it misses the image); stalks are vertical segments from
    the ground to ``stalk_height_m`` at ``stalk_distances_m`` ahead on both rows, clipped to
    the image.
    """
    if not 0.0 < distance_ratio < 1.0:
        raise ValueError(f"distance_ratio must lie strictly between 0 and 1, got {distance_ratio}")
    if lane_width_m <= 0 or pose.height_m <= 0:
        raise ValueError("lane_width_m and the camera height must be positive")
    d_left = distance_ratio * lane_width_m
    d_right = lane_width_m - d_left

    def visible(p_row: ArrayLike, q_row: ArrayLike) -> Segment | None:
        seg = _project_segment(camera, pose, np.asarray(p_row, float), np.asarray(q_row, float))
        if seg is None:
            return None
        (x1, y1), (x2, y2) = seg
        return seg if math.hypot(x2 - x1, y2 - y1) >= MIN_SEGMENT_PX else None

    back = -1.0e3  # rows reach behind the camera; near clipping keeps what is in front
    left = visible((back, d_left, 0.0), (row_far_m, d_left, 0.0))
    right = visible((back, -d_right, 0.0), (row_far_m, -d_right, 0.0))
    if left is None or right is None:
        which = "left" if left is None else "right"
        raise ValueError(
            f"the {which} row is not visible from this pose; no annotation can be drawn"
        )

    horizon = None
    if horizon_visible:
        horizon = _clip_line(horizon_from_gravity(pose.down_in_camera(), camera), camera)

    stalks = []
    for x in stalk_distances_m:
        for y in (d_left, -d_right):
            s = visible((x, y, 0.0), (x, y, stalk_height_m))
            if s is not None:
                stalks.append(s)
    return Annotation(
        image=image,
        image_size=(camera.width, camera.height),
        left_row=left,
        right_row=right,
        horizon=horizon,
        stalks=tuple(stalks),
    )


def _project_segment(
    camera: Camera, pose: CameraPose, p_row: FloatArray, q_row: FloatArray
) -> Segment | None:
    """Project a 3D segment (row frame), clipped to in front of the camera and to the image."""
    p, q = pose.to_camera(np.stack([p_row, q_row]))
    zp, zq = p[2], q[2]
    if zp < _NEAR_DEPTH_M and zq < _NEAR_DEPTH_M:
        return None
    if zp < _NEAR_DEPTH_M:
        p = p + (q - p) * (_NEAR_DEPTH_M - zp) / (zq - zp)
    elif zq < _NEAR_DEPTH_M:
        q = q + (p - q) * (_NEAR_DEPTH_M - zq) / (zp - zq)
    a, b = camera.project(np.stack([p, q]))
    return _clip_segment(a, b, camera)


def _clip_segment(a: FloatArray, b: FloatArray, camera: Camera) -> Segment | None:
    """Liang–Barsky clipping of the segment a→b to the image area."""
    lo_x, hi_x = -0.5, camera.width - 0.5
    lo_y, hi_y = -0.5, camera.height - 0.5
    d = b - a
    t0, t1 = 0.0, 1.0
    for p, q in (
        (-d[0], a[0] - lo_x),
        (d[0], hi_x - a[0]),
        (-d[1], a[1] - lo_y),
        (d[1], hi_y - a[1]),
    ):
        if p == 0.0:
            if q < 0.0:
                return None
            continue
        t = q / p
        if p < 0.0:
            t0 = max(t0, t)
        else:
            t1 = min(t1, t)
        if t0 > t1:
            return None
    s, e = a + t0 * d, a + t1 * d
    s = np.clip(s, [lo_x, lo_y], [hi_x, hi_y])
    e = np.clip(e, [lo_x, lo_y], [hi_x, hi_y])
    return (float(s[0]), float(s[1])), (float(e[0]), float(e[1]))


def _clip_line(line: FloatArray, camera: Camera) -> Segment | None:
    """The visible piece of an infinite image line, or None when it misses the image."""
    a, b, c = line
    # A point on the line and its direction, then clip a long segment.
    p0 = -c * np.array([a, b]) / (a * a + b * b)
    direction = np.array([-b, a])
    span = 10.0 * (camera.width + camera.height) + float(np.abs(p0).max())
    seg = _clip_segment(p0 - span * direction, p0 + span * direction, camera)
    if seg is None:
        return None
    (x1, y1), (x2, y2) = seg
    return seg if math.hypot(x2 - x1, y2 - y1) >= MIN_SEGMENT_PX else None
