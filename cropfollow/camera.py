"""Pinhole camera, camera pose over the ground, and rotation homographies H = K R K⁻¹.

Frames (DESIGN.md, "Conventions"):

- Image: x right, y down; integer coordinates are pixel centres, (0, 0) is the centre of the
  top-left pixel, so the image area spans [-0.5, width - 0.5] x [-0.5, height - 0.5].
- Camera frame C: X right, Y down, Z forward (optical axis). x = fx X/Z + cx, y = fy Y/Z + cy.
- Lens distortion (optional): OpenCV's radial-tangential model on the normalised coordinates
  (x, y) = (X/Z, Y/Z), r² = x² + y²:
  x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²),
  y_d = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y, then the pixel is
  K (x_d, y_d, 1). ``project`` and every homography here stay pinhole ("undistorted"
  pixels); ``distort_px`` and ``undistort_px`` move between those and the pixels a real lens
  records.
- Row frame W (the ground truth's world): origin on the ground below the camera centre,
  x along the crop rows (forward), y left, z up (REP 103).
- Level frame L: at the camera centre, X right, Y down (along gravity), Z forward and
  horizontal, turned by the heading φ about the vertical.

A camera pose is (height, roll, pitch, yaw) of the camera over flat ground:

- ``yaw_deg`` = heading φ: the yaw of the optical axis relative to the rows, counter-clockwise
  (to the left) positive; the rows' vanishing point then lies right of centre.
- ``pitch_deg`` = θ: the angle of the optical axis below horizontal (down positive).
- ``roll_deg`` = α: rotation of the camera about its optical axis, right-hand about the
  forward axis, i.e. positive when the camera's right side goes down (REP 103 roll). The
  horizon then rises to the right in the image.

With those, a vector v_L in the level frame has camera coordinates
v_C = Rz(-α) · Rx(θ) · v_L, and the row direction is v_L = (sin φ, 0, cos φ).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# TerraSentia's front OV2710 camera (720p), calibrated at 832x468 (16:9). Only fx, cx and cy
# were reported; square pixels (fy = fx) are assumed. Its lens distortion was not reported,
# so the default camera has none.
OV2710_832X468_FX_PX = 342.69  # TerraSentia's OV2710 calibration at 832x468
OV2710_832X468_CX_PX = 407.9  # TerraSentia's OV2710 calibration at 832x468
OV2710_832X468_CY_PX = 221.8  # TerraSentia's OV2710 calibration at 832x468
MODEL_INPUT_WIDTH_PX = 320  # paper, "Perception Model": 320 x 240 RGB
MODEL_INPUT_HEIGHT_PX = 240  # paper, "Perception Model"

_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
# OpenCV's distCoeffs order; optional in files, written only when one is nonzero.
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")
# Newton iterations of ``undistort_px``: it converges in a handful where the lens model is
# invertible; the tolerance is in normalised coordinates (1e-12 ≈ 1e-10 px at fx ≈ 300).
_UNDISTORT_MAX_ITERATIONS = 50
_UNDISTORT_TOLERANCE = 1e-12


class CameraError(ValueError):
    """A camera description that cannot be used; the message says what and how to fix it."""


def rotation_x(angle_rad: float) -> FloatArray:
    """Right-hand rotation about the X axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle_rad: float) -> FloatArray:
    """Right-hand rotation about the Y axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle_rad: float) -> FloatArray:
    """Right-hand rotation about the Z axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Row frame (x fwd, y left, z up) → camera-convention axes before any rotation
# (X right = -y, Y down = -z, Z forward = x).
_CAMERA_AXES_FROM_ROW = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels for images of ``width`` x ``height``, and optionally
    OpenCV's lens distortion coefficients (dimensionless, on normalised coordinates; see the
    module docstring). All five zero (the default) is a pinhole camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise CameraError(
                    f"camera {name} must be a positive number of pixels, got {value!r}"
                )
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise CameraError(
                    f"camera {name} must be a finite number, got {getattr(self, name)!r}"
                )
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise CameraError(
                    f"camera {name} must be a positive whole number of pixels, got {value!r}"
                )
        for name in DISTORTION_KEYS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise CameraError(f"camera {name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise CameraError(
                    f"camera {name} must be a finite number (a distortion coefficient; "
                    f"0 for none), got {value!r}"
                )

    # -- construction and files -------------------------------------------------------------

    @classmethod
    def default(cls) -> Camera:
        """The camera of the frames the model sees: TerraSentia's OV2710 at 320x240.

        The 832x468 calibration is resized (not cropped) to 320x240, as a plain
        ``cv2.resize(frame, (320, 240))`` does, so the whole field of view is kept and the
        pixels become non-square: fx ≈ 131.80, fy ≈ 175.74, cx ≈ 156.58, cy ≈ 113.50.
        """
        native = cls(
            fx=OV2710_832X468_FX_PX,
            fy=OV2710_832X468_FX_PX,
            cx=OV2710_832X468_CX_PX,
            cy=OV2710_832X468_CY_PX,
            width=832,
            height=468,
        )
        return native.resized(MODEL_INPUT_WIDTH_PX, MODEL_INPUT_HEIGHT_PX)

    @classmethod
    def from_dict(cls, data: Any) -> Camera:
        if not isinstance(data, dict):
            raise CameraError(
                f"a camera is a JSON object with keys {', '.join(_CAMERA_KEYS)}; got {type(data).__name__}"
            )
        missing = [k for k in _CAMERA_KEYS if k not in data]
        if missing:
            raise CameraError(
                f"camera is missing {', '.join(missing)}; a camera file needs {', '.join(_CAMERA_KEYS)}"
            )
        unknown = sorted(set(data) - set(_CAMERA_KEYS) - set(DISTORTION_KEYS) - {"comment"})
        if unknown:
            raise CameraError(
                f"camera has unknown key(s) {', '.join(unknown)}; allowed: "
                f"{', '.join(_CAMERA_KEYS)}, the optional distortion coefficients "
                f"{', '.join(DISTORTION_KEYS)} and an optional comment"
            )
        values: dict[str, Any] = {}
        for key in ("fx", "fy", "cx", "cy"):
            value = data[key]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise CameraError(f"camera {key} must be a number, got {value!r}")
            values[key] = float(value)
        for key in DISTORTION_KEYS:
            if key not in data:
                continue
            value = data[key]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise CameraError(
                    f"camera {key} must be a number (a distortion coefficient), got {value!r}"
                )
            values[key] = float(value)
        for key in ("width", "height"):
            value = data[key]
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            values[key] = value
        return cls(**values)

    @classmethod
    def load(cls, path: str | Path) -> Camera:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise CameraError(f"cannot read camera file {path}: {exc.strerror or exc}") from exc
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CameraError(f"camera file {path} is not valid JSON: {exc}") from exc
        try:
            return cls.from_dict(data)
        except CameraError as exc:
            raise CameraError(f"{path}: {exc}") from exc

    def to_dict(self) -> dict[str, Any]:
        """The camera as a JSON object; the distortion keys only when one is nonzero, so a
        pinhole camera's file is what it was before distortion existed."""
        data = asdict(self)
        if not self.has_distortion:
            for key in DISTORTION_KEYS:
                del data[key]
        return data

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n", encoding="utf-8")

    def resized(self, width: int, height: int) -> Camera:
        """The same camera after resizing its images to ``width`` x ``height``.

        Pixel centres map as x' = (x + 0.5)·sx − 0.5 (OpenCV's resize convention).
        The distortion coefficients act on normalised coordinates, so they carry over.
        """
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The same camera after cropping its images to the window at (x0, y0); the
        distortion coefficients carry over (they act on normalised coordinates)."""
        if x0 < 0 or y0 < 0 or x0 + width > self.width or y0 + height > self.height:
            raise CameraError(
                f"crop window {width}x{height} at ({x0}, {y0}) does not fit in a "
                f"{self.width}x{self.height} image"
            )
        return replace(self, cx=self.cx - x0, cy=self.cy - y0, width=width, height=height)

    # -- matrices -------------------------------------------------------------------------

    @property
    def K(self) -> FloatArray:  # noqa: N802 — K is the camera matrix's name everywhere
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K_inv(self) -> FloatArray:  # noqa: N802
        return np.array(
            [
                [1.0 / self.fx, 0.0, -self.cx / self.fx],
                [0.0, 1.0 / self.fy, -self.cy / self.fy],
                [0.0, 0.0, 1.0],
            ]
        )

    # -- lens distortion --------------------------------------------------------------------

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is nonzero."""
        return any(getattr(self, k) != 0.0 for k in DISTORTION_KEYS)

    @property
    def distortion(self) -> FloatArray:
        """(k1, k2, p1, p2, k3): OpenCV's ``distCoeffs`` order."""
        return np.array([getattr(self, k) for k in DISTORTION_KEYS])

    def _distort_normalised(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return xd, yd

    def distort_px(self, points_px: ArrayLike) -> FloatArray:
        """Pinhole (undistorted) pixels (N, 2) → the pixels the lens records them at (N, 2).

        Equal to ``cv2.projectPoints`` of the rays through them with this K and distortion.
        """
        px = np.atleast_2d(np.asarray(points_px, dtype=float))
        x = (px[:, 0] - self.cx) / self.fx
        y = (px[:, 1] - self.cy) / self.fy
        xd, yd = self._distort_normalised(x, y)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)

    def undistort_px(self, points_px: ArrayLike) -> FloatArray:
        """Recorded (distorted) pixels (N, 2) → pinhole pixels (N, 2): the inverse of
        ``distort_px``, as ``cv2.undistortPoints(points, K, dist, P=K)`` gives it.

        Solved by Newton's method from the distorted point, to 1e-12 in normalised
        coordinates (OpenCV's default stops after 5 plain iterations, too early for a
        strong wide-angle lens). Points where the lens model has no inverse nearby (beyond
        the radius where it folds back) come back as NaN.
        """
        px = np.atleast_2d(np.asarray(points_px, dtype=float))
        xd = (px[:, 0] - self.cx) / self.fx
        yd = (px[:, 1] - self.cy) / self.fy
        if not self.has_distortion:
            return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)
        x, y = xd.copy(), yd.copy()
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        converged = np.zeros(len(px), dtype=bool)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            for _ in range(_UNDISTORT_MAX_ITERATIONS):
                fx_, fy_ = self._distort_normalised(x, y)
                ex, ey = fx_ - xd, fy_ - yd
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                d_radial = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))  # d radial / d r2
                j11 = radial + x * d_radial * x + 2.0 * p1 * y + 6.0 * p2 * x
                j12 = x * d_radial * y + 2.0 * p1 * x + 2.0 * p2 * y
                j21 = y * d_radial * x + 2.0 * p1 * x + 2.0 * p2 * y
                j22 = radial + y * d_radial * y + 6.0 * p1 * y + 2.0 * p2 * x
                det = j11 * j22 - j12 * j21
                dx = (j22 * ex - j12 * ey) / det
                dy = (j11 * ey - j21 * ex) / det
                x, y = x - dx, y - dy
                converged = np.hypot(dx, dy) < _UNDISTORT_TOLERANCE
                if converged.all():
                    break
            # a fold of the model: the Jacobian's determinant changes sign there
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            d_radial = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))
            radially_increasing = radial + r2 * d_radial > 0.0  # d(r·radial)/dr
            fx_, fy_ = self._distort_normalised(x, y)
            residual = np.hypot(fx_ - xd, fy_ - yd)
        ok = converged & radially_increasing & (residual < 1e-9) & np.isfinite(x) & np.isfinite(y)
        x = np.where(ok, x, np.nan)
        y = np.where(ok, y, np.nan)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1)

    # -- projection -----------------------------------------------------------------------

    def project(self, points_cam: ArrayLike) -> FloatArray:
        """Camera-frame points (N, 3) → pixels (N, 2). Points at or behind Z = 0 give NaN."""
        p = np.atleast_2d(np.asarray(points_cam, dtype=float))
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, self.fx * p[:, 0] / z + self.cx, np.nan)
            y = np.where(z > 0, self.fy * p[:, 1] / z + self.cy, np.nan)
        return np.stack([x, y], axis=1)

    def back_project(self, pixels: ArrayLike, depth: ArrayLike = 1.0) -> FloatArray:
        """Pixels (N, 2) at depth Z (scalar or (N,)) → camera-frame points (N, 3)."""
        px = np.atleast_2d(np.asarray(pixels, dtype=float))
        z = np.broadcast_to(np.asarray(depth, dtype=float), (px.shape[0],))
        x = (px[:, 0] - self.cx) / self.fx * z
        y = (px[:, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1)

    def contains(self, pixels: ArrayLike, tol_px: float = 1e-6) -> NDArray[np.bool_]:
        """Whether each pixel lies inside the image area [-0.5, w − 0.5] x [-0.5, h − 0.5]."""
        px = np.atleast_2d(np.asarray(pixels, dtype=float))
        lo = -0.5 - tol_px
        return (
            (px[:, 0] >= lo)
            & (px[:, 0] <= self.width - 0.5 + tol_px)
            & (px[:, 1] >= lo)
            & (px[:, 1] <= self.height - 0.5 + tol_px)
        )


def camera_from_label_row(row: Mapping[str, str]) -> Camera | None:
    """A frame's camera, distortion included, from its labels.csv row's ``camera_*`` columns
    (``cropfollow sim dataset --randomise-camera`` writes them: camera_fx_px, camera_fy_px,
    camera_cx_px, camera_cy_px, camera_width_px, camera_height_px, camera_k1 … camera_k3).
    None when the row has no camera columns (the dataset's frames are all one camera's).
    Rows written before sizes and lenses were randomised lack the size and distortion
    columns: those frames had the default camera's size without distortion, and that is
    what comes back."""
    if not row.get("camera_fx_px"):
        return None

    def number(key: str, default: str | None = None) -> float:
        text = row.get(key) or default
        if text is None:
            raise CameraError(
                f"labels.csv row has camera_fx_px but no {key}; a camera needs "
                "camera_fx_px, camera_fy_px, camera_cx_px and camera_cy_px"
            )
        try:
            return float(text)
        except ValueError:
            raise CameraError(f"labels.csv column {key} must be a number, got {text!r}") from None

    def whole(key: str, default: int) -> int:
        value = number(key, str(default))
        if not value.is_integer():
            raise CameraError(f"labels.csv column {key} must be a whole number, got {value!r}")
        return int(value)

    return Camera(
        fx=number("camera_fx_px"),
        fy=number("camera_fy_px"),
        cx=number("camera_cx_px"),
        cy=number("camera_cy_px"),
        width=whole("camera_width_px", Camera.default().width),
        height=whole("camera_height_px", Camera.default().height),
        **{k: number(f"camera_{k}", "0") for k in DISTORTION_KEYS},
    )


@dataclass(frozen=True)
class CameraPose:
    """The camera over flat ground, relative to the crop rows (see the module docstring)."""

    height_m: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def camera_from_level(self) -> FloatArray:
        """R with v_C = R v_L: pitch down by θ, then roll by α about the optical axis."""
        return rotation_z(-math.radians(self.roll_deg)) @ rotation_x(math.radians(self.pitch_deg))

    def level_from_row(self) -> FloatArray:
        """R with v_L = R v_W for a direction in the row frame (x fwd, y left, z up)."""
        return rotation_y(math.radians(self.yaw_deg)) @ _CAMERA_AXES_FROM_ROW

    def camera_from_row(self) -> FloatArray:
        """R with v_C = R v_W."""
        return self.camera_from_level() @ self.level_from_row()

    def to_camera(self, points_row: ArrayLike) -> FloatArray:
        """Row-frame points (N, 3), in metres, → camera-frame points (N, 3)."""
        p = np.atleast_2d(np.asarray(points_row, dtype=float))
        centre = np.array([0.0, 0.0, self.height_m])
        return (p - centre) @ self.camera_from_row().T

    def down_in_camera(self) -> FloatArray:
        """Unit vector of gravity (the ground normal, pointing down) in the camera frame.

        Equal to (sin α cos θ, cos α cos θ, sin θ).
        """
        return self.camera_from_level() @ np.array([0.0, 1.0, 0.0])


# -- homographies --------------------------------------------------------------------------


def rotation_homography(camera: Camera, rotation: ArrayLike) -> FloatArray:
    """H = K R K⁻¹: the image of a camera turned by R about its centre (v' = R v)."""
    return camera.K @ np.asarray(rotation, dtype=float) @ camera.K_inv


def warp_points(homography: ArrayLike, points: ArrayLike) -> FloatArray:
    """Apply H to pixels (N, 2); points sent to infinity come back as ±inf or NaN."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    h = np.column_stack([p, np.ones(len(p))]) @ np.asarray(homography, dtype=float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[:, :2] / h[:, 2:3]


def cross3(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """a × b of two 3-vectors: ``np.cross``'s arithmetic without its generality, which costs
    ten times more per call (the keypoint decoding runs a few hundred per frame)."""
    a0, a1, a2 = np.asarray(a, dtype=float).reshape(3).tolist()
    b0, b1, b2 = np.asarray(b, dtype=float).reshape(3).tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def warp_line(homography: ArrayLike, line: ArrayLike) -> FloatArray:
    """Apply H to a homogeneous line l (a x + b y + c = 0): l' = H⁻ᵀ l, scaled to |(a, b)| = 1.

    H⁻ᵀ ∝ the cofactor matrix of H (rows: the cross products of H's rows); the scale 1/det
    goes with the normalisation, its sign is kept. Scalar arithmetic: a 3x3 solve through
    numpy costs more in call overhead than in sums.
    """
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(homography, dtype=float).tolist()
    x, y, z = np.asarray(line, dtype=float).reshape(3).tolist()
    c1 = (e * i - f * h, f * g - d * i, d * h - e * g)  # row 2 × row 3
    c2 = (h * c - i * b, i * a - g * c, g * b - h * a)  # row 3 × row 1
    c3 = (b * f - c * e, c * d - a * f, a * e - b * d)  # row 1 × row 2
    det = a * c1[0] + b * c1[1] + c * c1[2]
    if det == 0.0:
        raise np.linalg.LinAlgError("the homography is singular")
    sign = 1.0 if det > 0 else -1.0
    out = np.array(
        [
            sign * (c1[0] * x + c1[1] * y + c1[2] * z),
            sign * (c2[0] * x + c2[1] * y + c2[2] * z),
            sign * (c3[0] * x + c3[1] * y + c3[2] * z),
        ]
    )
    return normalize_line(out)


def warp_segments(homography: ArrayLike, segments: ArrayLike) -> FloatArray:
    """Apply H to line segments (N, 2, 2) given by their endpoints."""
    s = np.asarray(segments, dtype=float)
    return warp_points(homography, s.reshape(-1, 2)).reshape(s.shape)


def normalize_line(line: ArrayLike) -> FloatArray:
    """Scale a homogeneous line so that (a, b) is a unit vector: a·x + b·y + c is a distance."""
    v = np.asarray(line, dtype=float)
    n = math.hypot(v[0], v[1])
    if n == 0.0:
        raise ValueError("the line at infinity has no direction in the image")
    return v / n


def line_through(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """The homogeneous line through two pixels, normalised (see ``normalize_line``)."""
    a = np.array([p[0], p[1], 1.0], dtype=float)
    b = np.array([q[0], q[1], 1.0], dtype=float)
    return normalize_line(cross3(a, b))


def warp_image(
    image: NDArray[Any],
    homography: ArrayLike,
    size: tuple[int, int] | None = None,
    fill: float = 0.0,
) -> NDArray[Any]:
    """Warp an image (H, W[, C]) by H with bilinear sampling; ``size`` is (width, height).

    Pure numpy, so that the domain package stays free of OpenCV; for frames in a hot loop use
    ``cv2.warpPerspective`` with the same H.
    """
    src = np.asarray(image)
    out_w, out_h = size if size is not None else (src.shape[1], src.shape[0])
    h_inv = np.linalg.inv(np.asarray(homography, dtype=float))
    ys, xs = np.mgrid[0:out_h, 0:out_w]
    dst = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=0).astype(float)
    s = h_inv @ dst
    with np.errstate(divide="ignore", invalid="ignore"):
        sx = s[0] / s[2]
        sy = s[1] / s[2]
    valid = (s[2] > 0) & (sx >= 0) & (sx <= src.shape[1] - 1) & (sy >= 0) & (sy <= src.shape[0] - 1)
    sx = np.where(valid, sx, 0.0)
    sy = np.where(valid, sy, 0.0)
    x0 = np.clip(np.floor(sx).astype(int), 0, src.shape[1] - 1)
    y0 = np.clip(np.floor(sy).astype(int), 0, src.shape[0] - 1)
    x1 = np.clip(x0 + 1, 0, src.shape[1] - 1)
    y1 = np.clip(y0 + 1, 0, src.shape[0] - 1)
    wx = sx - x0
    wy = sy - y0
    img = src.astype(float)
    if img.ndim == 2:
        img = img[:, :, None]
    wx = wx[:, None]
    wy = wy[:, None]
    top = img[y0, x0] * (1 - wx) + img[y0, x1] * wx
    bottom = img[y1, x0] * (1 - wx) + img[y1, x1] * wx
    values = top * (1 - wy) + bottom * wy
    values[~valid] = fill
    out = values.reshape(out_h, out_w, img.shape[2])
    if src.ndim == 2:
        out = out[:, :, 0]
    if np.issubdtype(src.dtype, np.integer):
        info = np.iinfo(src.dtype)
        out = np.clip(np.rint(out), info.min, info.max)
    return out.astype(src.dtype)
