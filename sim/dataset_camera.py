"""A dataset run's own camera: mount, field of view, sensor mode and lens, drawn per run.

A network trained on one camera learns that camera, so ``cropfollow sim dataset
--randomise-camera`` gives each run its own (``draw_camera_mount``): mount height, pitch and
roll, horizontal field of view, image size and pixel aspect (a real sensor mode), and a
barrel lens distortion in OpenCV's radial-tangential model (``cropfollow.camera``).

The frame is what such a lens records: the existing renderer draws a *pinhole* frame of the
run's camera matrix K on a canvas wide enough for every recorded pixel's ray
(``LensRemap.canvas``), and ``cv2.remap`` moves each recorded (distorted) pixel's colour from
its undistorted source pixel there; sensor noise is added afterwards, as the sensor adds it
behind the lens. Annotations stay in the *pinhole* (undistorted) pixels of the run's camera,
so ``cropfollow.rows`` reads them with K alone; ``Camera.distort_px`` takes their points to
where the lens put them in the frame. Labels (φ, d) do not depend on the lens.

``camera_from_row`` rebuilds a frame's camera, distortion included, from its labels.csv row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import DISTORTION_KEYS, Camera, CameraError, camera_from_label_row
from sim.render import NOISE_BANK_PX

# Extra labels.csv columns written only with randomise_camera: each frame's camera and mount,
# so that evaluation can break results down by mount and a model can use the frame's own
# camera (``camera_from_row``).
CAMERA_COLUMNS = (
    "camera_height_m",
    "camera_pitch_deg",
    "camera_roll_deg",
    "camera_hfov_deg",
    "camera_fx_px",
    "camera_fy_px",
    "camera_cx_px",
    "camera_cy_px",
    "camera_width_px",
    "camera_height_px",
    "camera_k1",
    "camera_k2",
    "camera_p1",
    "camera_p2",
    "camera_k3",
)
# Per-run camera mount ranges, uniform: design choices bracketing the default mount
# (sim/scenario.py CameraSpec: 0.32 m, 10° down): from slightly up through level to well
# down, a camera fitted slightly crooked, and the heights of small under-canopy robots.
# Pitch is down positive and roll positive when the camera's right side goes down
# (cropfollow/camera.py). Terrain roll and pitch still add to the mount.
MOUNT_PITCH_DEG = (-5.0, 15.0)  # [°] design choice, around the default 10°
MOUNT_ROLL_DEG = (-5.0, 5.0)  # [°] design choice: a crooked fitting, not a tipped robot
MOUNT_HEIGHT_M = (0.2, 0.6)  # [m] design choice, around the default 0.32 m
# Horizontal field of view of the lens, uniform: the angle between the rays recorded at the
# frame's left and right edges (CameraMount.camera). A design choice like the mount: it
# brackets the default camera's ≈101° (the OV2710's calibration at 320x240), from narrower
# lenses to the wide ones small robots carry.
MOUNT_HFOV_DEG = (80.0, 115.0)
# Image size and pixel aspect (fy/fx) per run, one mode drawn uniformly: the low-resolution
# modes UVC board cameras stream and small robots use, 4:3 and 16:9, with square pixels
# (a native mode), plus the default camera's pipeline (a 16:9 sensor squeezed to the
# model's 320x240, fy/fx = 4/3). Bigger modes cost rendering time in proportion to their
# pixels and the training loader resizes every frame to the model's input anyway.
SENSOR_MODES: tuple[tuple[int, int, float | None], ...] = (
    (320, 240, 1.0),  # QVGA, 4:3
    (424, 240, 1.0),  # 16:9 (RealSense-style low mode)
    (480, 360, 1.0),  # 4:3
    (640, 360, 1.0),  # nHD, 16:9
    (640, 480, 1.0),  # VGA, 4:3
    (320, 240, None),  # the default camera: None keeps its pixel aspect (≈ 4/3)
)
# Lens distortion per run (OpenCV's coefficients, dimensionless). A design choice: barrel
# distortion up to what wide-angle board-camera calibrations report (OpenCV's own
# calibration sample gives k1 ≈ −0.28, k2 ≈ 0.07), none at the other end. k2 = c·|k1| with
# c in LENS_K2_PER_K1: with c ≥ 0.15 > 0.45·|k1| the radial map r(1 + k1 r² + k2 r⁴) keeps
# increasing at every radius (its derivative 1 + 3k1 r² + 5k2 r⁴ has no real root when
# k2 > 0.45 k1²), so every recorded pixel has exactly one source ray whatever the field of
# view. Tangential terms from a slightly decentred lens; k3 stays 0 (it is the first term
# to go wild outside the calibrated area).
LENS_K1 = (-0.30, 0.0)
LENS_K2_PER_K1 = (0.15, 0.35)
LENS_TANGENTIAL_MAX = 1.0e-3  # |p1|, |p2| ≤ this, uniform
# Canvas margin beyond the outermost source pixel: bilinear sampling reads one pixel on.
_CANVAS_MARGIN_PX = 2
# Sensor noise added after the lens: a tile larger than the frame, read at a random offset
# per frame (as the renderer does), so frames do not share one noise pattern.
_NOISE_TILE_EXTRA_PX = (61, 47)


@dataclass(frozen=True)
class CameraMount:
    """One run's camera: mount height, pitch (down positive), roll, horizontal field of view
    of the lens, image size, pixel aspect (fy/fx; None keeps the default camera's) and lens
    distortion. The defaults past ``hfov_deg`` are the default camera's frame without a lens
    model."""

    height_m: float
    pitch_deg: float
    roll_deg: float
    hfov_deg: float
    width_px: int = 320
    height_px: int = 240
    pixel_aspect: float | None = None
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def camera(self) -> Camera:
        """The run's camera.

        Principal point at the default camera's relative position in the frame; fx such
        that the rays recorded at the left and right edges (taken as ``width/2`` either side
        of centre, the radial terms counted) are ``hfov_deg`` apart:
        fx = (width/2) / (t (1 + k1 t² + k2 t⁴)), t = tan(hfov/2). Without distortion that is
        the pinhole's 2·atan(width / 2fx).
        """
        base = Camera.default()
        w, h = self.width_px, self.height_px
        aspect = base.fy / base.fx if self.pixel_aspect is None else self.pixel_aspect
        t = math.tan(0.5 * math.radians(self.hfov_deg))
        fx = 0.5 * w / (t * (1.0 + self.k1 * t**2 + self.k2 * t**4))
        return Camera(
            fx=fx,
            fy=fx * aspect,
            cx=(base.cx + 0.5) * w / base.width - 0.5,
            cy=(base.cy + 0.5) * h / base.height - 0.5,
            width=w,
            height=h,
            k1=self.k1,
            k2=self.k2,
            p1=self.p1,
            p2=self.p2,
        )

    def columns(self, camera: Camera) -> dict[str, str]:
        """This mount's CAMERA_COLUMNS values for labels.csv, ``camera`` being ``camera()``."""
        return {
            "camera_height_m": f"{self.height_m:.4f}",
            "camera_pitch_deg": f"{self.pitch_deg:.4f}",
            "camera_roll_deg": f"{self.roll_deg:.4f}",
            "camera_hfov_deg": f"{self.hfov_deg:.4f}",
            "camera_fx_px": f"{camera.fx:.6f}",
            "camera_fy_px": f"{camera.fy:.6f}",
            "camera_cx_px": f"{camera.cx:.6f}",
            "camera_cy_px": f"{camera.cy:.6f}",
            "camera_width_px": str(camera.width),
            "camera_height_px": str(camera.height),
            **{f"camera_{k}": f"{getattr(camera, k):.9f}" for k in DISTORTION_KEYS},
        }


def draw_camera_mount(rng: np.random.Generator) -> CameraMount:
    """A camera drawn uniformly from the MOUNT_*, SENSOR_MODES and LENS_* ranges."""
    # the mount first, in the order it was always drawn in
    height_m = float(rng.uniform(*MOUNT_HEIGHT_M))
    pitch_deg = float(rng.uniform(*MOUNT_PITCH_DEG))
    roll_deg = float(rng.uniform(*MOUNT_ROLL_DEG))
    hfov_deg = float(rng.uniform(*MOUNT_HFOV_DEG))
    width_px, height_px, aspect = SENSOR_MODES[int(rng.integers(len(SENSOR_MODES)))]
    k1 = float(rng.uniform(*LENS_K1))
    k2 = float(rng.uniform(*LENS_K2_PER_K1)) * abs(k1)
    p1, p2 = (float(v) for v in rng.uniform(-LENS_TANGENTIAL_MAX, LENS_TANGENTIAL_MAX, 2))
    return CameraMount(
        height_m, pitch_deg, roll_deg, hfov_deg, width_px, height_px, aspect, k1, k2, p1, p2
    )


def camera_from_row(row: dict[str, str]) -> Camera | None:
    """The frame's camera, distortion included, from its labels.csv row; None when the row
    has no camera columns. The work is ``cropfollow.camera.camera_from_label_row``'s, so that
    training (which may import only cropfollow) reads the same columns the same way."""
    return camera_from_label_row(row)


class LensRemap:
    """Turns pinhole frames of ``canvas`` into the frames ``camera``'s lens records.

    ``canvas`` is the pinhole camera with ``camera``'s K, grown on each side to hold the
    undistorted source of every recorded pixel; the maps are computed once per camera.
    """

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        ys, xs = np.mgrid[0 : camera.height, 0 : camera.width]
        recorded = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
        source = camera.undistort_px(recorded)
        if not np.isfinite(source).all():
            raise CameraError(
                "the lens model folds back inside the frame (some recorded pixels have no "
                "source ray); use a smaller |k1| or a larger k2"
            )
        left = max(0, math.ceil(-source[:, 0].min()) + _CANVAS_MARGIN_PX)
        top = max(0, math.ceil(-source[:, 1].min()) + _CANVAS_MARGIN_PX)
        right = max(0, math.ceil(source[:, 0].max() - (camera.width - 1)) + _CANVAS_MARGIN_PX)
        bottom = max(0, math.ceil(source[:, 1].max() - (camera.height - 1)) + _CANVAS_MARGIN_PX)
        # sim/render.py takes its noise offset modulo (bank − size + 1) even with no noise,
        # which divides by zero for a canvas one pixel larger than its noise bank: grow such
        # a canvas by a pixel (until the renderer checks its size first)
        if camera.width + left + right == NOISE_BANK_PX[0] + 1:
            right += 1
        if camera.height + top + bottom == NOISE_BANK_PX[1] + 1:
            bottom += 1
        self.offset_px = (left, top)
        self.canvas = Camera(
            camera.fx,
            camera.fy,
            camera.cx + left,
            camera.cy + top,
            camera.width + left + right,
            camera.height + top + bottom,
        )
        shape = (camera.height, camera.width)
        self.map_x = (source[:, 0] + left).reshape(shape).astype(np.float32)
        self.map_y = (source[:, 1] + top).reshape(shape).astype(np.float32)

    def apply(self, canvas_frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """A pinhole frame of ``canvas`` (H, W[, 3]) → the recorded frame of ``camera``."""
        import cv2

        expected = (self.canvas.height, self.canvas.width)
        if canvas_frame.shape[:2] != expected:
            raise ValueError(
                f"the canvas frame is {canvas_frame.shape[1]}x{canvas_frame.shape[0]}; "
                f"this lens needs {expected[1]}x{expected[0]} (LensRemap.canvas)"
            )
        return cv2.remap(
            canvas_frame,
            self.map_x,
            self.map_y,
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )


class SensorNoise:
    """Gaussian pixel noise of ``std`` grey levels on ``width`` x ``height`` frames, from a
    tile drawn once and read at a random offset per frame (saturating uint8 maths)."""

    def __init__(self, std: float, width: int, height: int, rng: np.random.Generator) -> None:
        self.std = std
        self.size = (width, height)
        self.rng = rng
        tile_w, tile_h = width + _NOISE_TILE_EXTRA_PX[0], height + _NOISE_TILE_EXTRA_PX[1]
        noise = rng.standard_normal((tile_h, tile_w, 3)).astype(np.float32) * std
        self.add = np.clip(noise, 0, 255).astype(np.uint8)
        self.sub = np.clip(-noise, 0, 255).astype(np.uint8)

    def apply(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        import cv2

        if self.std <= 0:
            return frame
        w, h = self.size
        ox = int(self.rng.integers(_NOISE_TILE_EXTRA_PX[0] + 1))
        oy = int(self.rng.integers(_NOISE_TILE_EXTRA_PX[1] + 1))
        cv2.add(frame, self.add[oy : oy + h, ox : ox + w], dst=frame)
        cv2.subtract(frame, self.sub[oy : oy + h, ox : ox + w], dst=frame)
        return frame
