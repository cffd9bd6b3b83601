"""The camera renderer: a field seen from a camera pose, as a BGR uint8 frame.

Pure numpy + OpenCV on one core. A frame is built in layers:

1. ground: the periodic soil tile warped onto the ground plane by the homography
   K [r₁ r₂ t] (world z = 0 → image), ``BORDER_WRAP`` making it endless;
2. sky (or, under a closed canopy, the dim green light through it) above the horizon;
3. plants: every stalk and leaf is a world polyline (``sim.field.Primitives``); the visible
   ones are transformed and projected at once, grouped by depth band (far to near, the
   painter's order), line width in pixels and colour, and drawn as thick polylines;
4. the camera: lighting and exposure gain, motion blur, a leaf brushing the lens, noise.

``FrameEffects`` holds what changes from frame to frame (exposure, blur, lens leaf, noise
offset), so that rendering itself is a pure function of its inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import horizon_from_gravity
from sim.field import PALETTE_BGR, TEXTURE_PX, TEXTURE_RES_M, Field

Image = NDArray[np.uint8]

NEAR_M = 0.04  # nearer points are pushed to this depth
BEHIND_M = 0.6  # plants up to this far behind the camera's s can still reach into view
VIEW_EARLY_M = 22.0  # how far ahead plants are drawn, horizon visible
VIEW_CLOSED_M = 14.0  # under a closed canopy nothing further shows
BAND_RATIO = 1.4  # depth bands grow geometrically: each is 40% deeper than the last
# Level of detail: beyond a distance L along the row only a share (L / distance)² of the
# primitives is drawn, each widened by the inverse square root of that share, so that distant
# rows keep their look at a fraction of the cost. L is set per field so that about
# PRIMITIVE_BUDGET primitives are in play (≈ 3·L·density of primitives per metre).
PRIMITIVE_BUDGET = 1050
LOD_RANGE_M = (0.7, 2.5)
# Under a closed canopy the rows beyond the lane's two are mostly hidden behind them: draw
# this share of their primitives (widened to match).
OUTER_ROW_SHARE_CLOSED = 0.35
WIDTH_STEP = 0.27  # log step of the line-width ladder: widths within ~14% share a draw call
COARSE_SPINE_M = 1.0  # beyond this depth a leaf is drawn through every other spine point
SHIFT = 2  # sub-pixel bits for cv2 drawing
NOISE_BANK_PX = (512, 384)  # noise tile, larger than a frame so offsets vary it
NOISE_BANK_MARGIN_PX = 64  # a frame larger than the tile gets a tile this much larger


def noise_bank_px(width: int, height: int) -> tuple[int, int]:
    """The noise tile for frames of width x height: the standard tile when they fit in it
    (so those frames stay what they always were), else one a margin larger than the frame."""
    if width <= NOISE_BANK_PX[0] and height <= NOISE_BANK_PX[1]:
        return NOISE_BANK_PX
    return (
        max(NOISE_BANK_PX[0], width + NOISE_BANK_MARGIN_PX),
        max(NOISE_BANK_PX[1], height + NOISE_BANK_MARGIN_PX),
    )


SKY_ZENITH_BGR = np.array([205, 150, 95], np.float32)
SKY_HORIZON_BGR = np.array([235, 215, 200], np.float32)
CANOPY_LIGHT_BGR = np.array([70, 120, 95], np.float32)


@dataclass(frozen=True)
class CameraWorldPose:
    """The camera in the world: position (m), yaw about z (CCW from +x), pitch down, roll."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    pitch_rad: float = 0.0
    roll_rad: float = 0.0

    def camera_from_world(self) -> NDArray[np.float64]:
        # The row frame of cropfollow.camera is a world frame; yaw is measured from its x.
        return CameraPose(
            self.z_m,
            math.degrees(self.roll_rad),
            math.degrees(self.pitch_rad),
            math.degrees(self.yaw_rad),
        ).camera_from_row()


@dataclass(frozen=True)
class LensLeaf:
    """A leaf over the lens: centre (fractions of width/height), angle, size and opacity."""

    cx: float
    cy: float
    angle_deg: float
    length: float  # fraction of the image diagonal
    width: float  # fraction of the image diagonal
    opacity: float


@dataclass(frozen=True)
class FrameEffects:
    gain: float = 1.0
    blur_x_px: float = 0.0
    blur_y_px: float = 0.0
    noise_offset: tuple[int, int] = (0, 0)
    lens_leaf: LensLeaf | None = None


@dataclass(frozen=True)
class GroundFrames:
    """The homographies that put the soil tile on the ground plane, warped at half resolution
    (both looks; the field look also maps its row shadows through them)."""

    world_from_tex: NDArray[np.float64]  # texel (u, v, 1) → ground (X, Y, 1)
    image_from_world: NDArray[np.float64]  # ground (X, Y, 1) → image pixel
    to_half: NDArray[np.float64]  # image pixel of the rows from ``top`` → half-resolution pixel
    half_size: tuple[int, int]  # (width, height) of the half-resolution ground


def ground_frames(
    cam: Camera, r: NDArray[np.float64], c: NDArray[np.float64], top: int
) -> GroundFrames:
    """The ground's homographies for camera rotation ``r`` at ``c``, image rows from ``top``."""
    tile_m = TEXTURE_PX * TEXTURE_RES_M
    ox = math.floor(c[0] / tile_m) * tile_m
    oy = math.floor(c[1] / tile_m) * tile_m
    # Texture pixel (u, v) ↔ world (ox + u·res, oy + v·res, 0).
    world_from_tex = np.array([[TEXTURE_RES_M, 0, ox], [0, TEXTURE_RES_M, oy], [0, 0, 1.0]])
    image_from_world = cam.K @ np.column_stack([r[:, 0], r[:, 1], -r @ c])
    # Warp at half resolution and scale up: the soil is soft at this range anyway, and the
    # warp is the renderer's largest fixed cost.
    half_w, half_h = (cam.width + 1) // 2, (cam.height - top + 1) // 2
    sx, sy = half_w / cam.width, half_h / (cam.height - top)
    # Pixel centres: x_small = (x + 0.5)·sx − 0.5, y_small = (y − top + 0.5)·sy − 0.5.
    to_half = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, (0.5 - top) * sy - 0.5], [0, 0, 1.0]])
    return GroundFrames(world_from_tex, image_from_world, to_half, (half_w, half_h))


def warp_ground(
    texture: Image,
    cam: Camera,
    r: NDArray[np.float64],
    c: NDArray[np.float64],
    top: int,
    out: Image,
) -> None:
    """The periodic soil ``texture`` (TEXTURE_PX² texels of TEXTURE_RES_M) on the ground plane
    seen from camera rotation ``r`` at ``c``, into ``out``'s rows from ``top`` down (both looks)."""
    if top >= cam.height:
        return
    g = ground_frames(cam, r, c, top)
    h = g.image_from_world @ g.world_from_tex
    to_half, (half_w, half_h) = g.to_half, g.half_size
    small = cv2.warpPerspective(
        texture, to_half @ h, (half_w, half_h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP
    )
    cv2.resize(small, (cam.width, cam.height - top), dst=out[top:], interpolation=cv2.INTER_LINEAR)


class Renderer:
    """Draws one field for one camera; holds what is worth preparing once."""

    def __init__(self, field: Field, camera: Camera) -> None:
        self.field = field
        self.camera = camera
        sc = field.scenario
        # The field look (sim.render_field) draws the same field its own way; this class
        # stays the entry point so that every caller gets the look its scenario asks for.
        self._look = None
        if sc.render.look == "field":
            from sim.render_field import FieldRenderer

            self._look = FieldRenderer(field, camera)
            return
        light = sc.lighting
        sun = (1.0 - light.overcast) * math.sin(math.radians(max(light.sun_elevation_deg, 1.0)))
        self.scene_gain = 0.65 + 0.45 * sun
        self.lane_gain = self.scene_gain * (1.0 - 0.55 * light.canopy_darkness)
        self.closed = sc.canopy_closed
        self.view_m = VIEW_CLOSED_M if self.closed else VIEW_EARLY_M
        # Sky gradient, three frames tall so any horizon row can be sliced out of it.
        h = camera.height
        t = np.clip((np.arange(3 * h) - 2 * h) / (-1.2 * h), 0.0, 1.0)[:, None]  # 0 at horizon
        top = CANOPY_LIGHT_BGR * 0.55 if self.closed else SKY_ZENITH_BGR
        bottom = CANOPY_LIGHT_BGR if self.closed else SKY_HORIZON_BGR
        column = bottom[None, :] * (1 - t) + top[None, :] * t
        self.sky = np.ascontiguousarray(
            np.broadcast_to(
                np.clip(column, 0, 255).astype(np.uint8)[:, None, :], (3 * h, camera.width, 3)
            )
        )
        # Sensor noise, split into what it adds and what it takes for saturating uint8 maths.
        rng = np.random.default_rng(sc.seed + 7919)
        self.noise_bank = noise_bank_px(camera.width, camera.height)
        bank_w, bank_h = self.noise_bank
        noise = rng.standard_normal((bank_h, bank_w, 3)).astype(np.float32)
        noise *= sc.camera.noise_std
        self.noise_add = np.clip(noise, 0, 255).astype(np.uint8)
        self.noise_sub = np.clip(-noise, 0, 255).astype(np.uint8)
        self.palette_bgr = [tuple(float(c) for c in bgr) for bgr in PALETTE_BGR]
        self.f_mean = 0.5 * (camera.fx + camera.fy)
        prim = field.primitives
        density = len(prim.s) / max(float(prim.s[-1] - prim.s[0]), 1.0) if len(prim.s) else 1.0
        self.lod_full_m = float(np.clip(PRIMITIVE_BUDGET / (3.0 * density), *LOD_RANGE_M))

    # -- layers ---------------------------------------------------------------------------

    def _ground(
        self,
        r: NDArray[np.float64],
        c: NDArray[np.float64],
        horizon: NDArray[np.float64],
        out: Image,
    ) -> None:
        # Only the rows below the highest point of the horizon show ground.
        warp_ground(self.field.ground_texture, self.camera, r, c, self._ground_top(horizon), out)

    def _ground_top(self, horizon: NDArray[np.float64]) -> int:
        """The first image row that can show ground (the horizon's highest point, clamped)."""
        cam = self.camera
        a, b, c = horizon
        if abs(b) < 1e-9:
            return 0
        ys = [-(a * x + c) / b for x in (-0.5, cam.width - 0.5)]
        return int(np.clip(math.floor(min(ys)) - 1, 0, cam.height))

    def _sky(self, line: NDArray[np.float64], out: Image) -> None:
        """Fill the image above the horizon ``line`` (l·p < 0 there) with the sky gradient."""
        cam = self.camera
        corners = np.array(
            [[-1, -1], [cam.width, -1], [cam.width, cam.height], [-1, cam.height]], float
        )
        side = corners @ line[:2] + line[2]
        poly = []
        for i in range(4):
            p, q = corners[i], corners[(i + 1) % 4]
            sp, sq = side[i], side[(i + 1) % 4]
            if sp < 0:
                poly.append(p)
            if (sp < 0) != (sq < 0):
                poly.append(p + (q - p) * (sp / (sp - sq)))
        if len(poly) < 3:
            return
        a, b, cc = line
        y_h = -(a * cam.cx + cc) / b if abs(b) > 1e-9 else -cam.height
        off = int(np.clip(2 * cam.height - y_h, 0, 2 * cam.height))
        mask = np.zeros((cam.height, cam.width), np.uint8)
        cv2.fillPoly(
            mask,
            [np.round(np.asarray(poly) * (1 << SHIFT)).astype(np.int32)],
            255,
            cv2.LINE_8,
            SHIFT,
        )
        cv2.copyTo(self.sky[off : off + cam.height], mask, out)

    def _plants(
        self, r: NDArray[np.float64], c: NDArray[np.float64], s_cam: float, out: Image
    ) -> None:
        cam = self.camera
        prim = self.field.primitives
        i0, i1 = np.searchsorted(prim.s, [s_cam - BEHIND_M, s_cam + self.view_m])
        if i1 <= i0:
            return
        ahead = np.abs(prim.s[i0:i1] - s_cam)
        share = np.minimum(1.0, (self.lod_full_m / np.maximum(ahead, 1e-3)) ** 2)
        if self.closed:
            rows = prim.row[i0:i1]
            outer = (rows != self.field.left_row) & (rows != self.field.right_row) & (rows >= 0)
            share = np.where(outer, share * OUTER_ROW_SHARE_CLOSED, share)
        keep = np.nonzero(prim.lod_rank[i0:i1] < share)[0]
        pts = prim.points[i0:i1][keep]
        width = prim.width_m[i0:i1][keep] / np.sqrt(share[keep])
        colours = prim.colour[i0:i1][keep]
        straight = prim.straight[i0:i1][keep]
        n = len(pts)
        local = (pts.reshape(-1, 3) - c.astype(np.float32)) @ r.T.astype(np.float32)
        z = np.ascontiguousarray(local[:, 2])
        zc = np.maximum(z, NEAR_M)
        u = np.clip(cam.fx * local[:, 0] / zc + cam.cx, -4000, 4000).reshape(n, -1)
        v = np.clip(cam.fy * local[:, 1] / zc + cam.cy, -4000, 4000).reshape(n, -1)
        z = z.reshape(n, -1)
        zpos = np.maximum(z.mean(axis=1), NEAR_M)
        # Widths on a geometric ladder (1, 2, 3, 4, 5, 7, 9, 12, ...) so that few groups form.
        raw = np.maximum(self.f_mean * width / zpos, 1.0)
        thick = np.minimum(
            np.rint(np.exp(np.rint(np.log(raw) / WIDTH_STEP) * WIDTH_STEP)), 80
        ).astype(np.int32)
        # In front of the camera and inside the frame (projected bounds, widened by the line).
        visible = (
            (z.max(axis=1) > NEAR_M)
            & (u.max(axis=1) > -thick)
            & (u.min(axis=1) < cam.width + thick)
            & (v.max(axis=1) > -thick)
            & (v.min(axis=1) < cam.height + thick)
        )
        idx = np.nonzero(visible)[0]
        if len(idx) == 0:
            return
        raw_band = np.floor(np.log(zpos[idx] / NEAR_M) / math.log(BAND_RATIO)).astype(np.int64)
        far = int(raw_band.max())
        band = far - raw_band  # far first
        colour = colours[idx].astype(np.int64)
        coarse_band = far - math.floor(math.log(COARSE_SPINE_M / NEAR_M) / math.log(BAND_RATIO))
        key = (
            (band << 20)
            | (straight[idx].astype(np.int64) << 19)
            | (thick[idx].astype(np.int64) << 6)
            | colour
        )
        order = np.argsort(key, kind="stable")
        key = key[order]
        scale = float(1 << SHIFT)
        fixed = np.empty((len(idx), u.shape[1], 2), np.int32)
        fixed[:, :, 0] = np.rint(u[idx][order] * scale)
        fixed[:, :, 1] = np.rint(v[idx][order] * scale)
        coarse = np.ascontiguousarray(fixed[:, ::2])
        ends = np.ascontiguousarray(fixed[:, [0, -1]])
        cuts = np.nonzero(np.diff(key))[0] + 1
        starts = np.concatenate([[0], cuts])
        stops = np.concatenate([cuts, [len(key)]])
        palette = self.palette_bgr
        for a, b, k in zip(starts.tolist(), stops.tolist(), key[starts].tolist(), strict=True):
            if (k >> 19) & 1:
                group = ends[a:b]
            elif (k >> 20) <= coarse_band:
                group = coarse[a:b]
            else:
                group = fixed[a:b]
            cv2.polylines(out, group, False, palette[k & 63], (k >> 6) & 0x1FFF, cv2.LINE_8, SHIFT)

    def _lens_leaf(self, leaf: LensLeaf, out: Image) -> None:
        lens_leaf_overlay(self.camera, leaf, out)

    # -- the frame ------------------------------------------------------------------------

    def render(self, pose: CameraWorldPose, effects: FrameEffects | None = None) -> Image:
        if self._look is not None:
            return self._look.render(pose, effects)
        fx = effects or FrameEffects()
        cam = self.camera
        r = pose.camera_from_world()
        c = np.array([pose.x_m, pose.y_m, pose.z_m])
        s_cam, _, _ = self.field.centre.locate(pose.x_m, pose.y_m)
        out = np.empty((cam.height, cam.width, 3), np.uint8)
        # The horizon: the vanishing line of the ground, from gravity in the camera frame.
        horizon = horizon_from_gravity(r @ np.array([0.0, 0.0, -1.0]), cam)
        self._ground(r, c, horizon, out)
        self._sky(horizon, out)
        self._plants(r, c, s_cam, out)
        gain = self.lane_gain * fx.gain
        if abs(gain - 1.0) > 1e-3:
            cv2.convertScaleAbs(out, out, alpha=gain)
        kx, ky = round(fx.blur_x_px), round(fx.blur_y_px)
        if kx >= 2 or ky >= 2:
            cv2.blur(out, (max(kx, 1), max(ky, 1)), dst=out)
        if fx.lens_leaf is not None:
            self._lens_leaf(fx.lens_leaf, out)
        ox = fx.noise_offset[0] % (self.noise_bank[0] - cam.width + 1)
        oy = fx.noise_offset[1] % (self.noise_bank[1] - cam.height + 1)
        if self.field.scenario.camera.noise_std > 0:
            cv2.add(out, self.noise_add[oy : oy + cam.height, ox : ox + cam.width], dst=out)
            cv2.subtract(out, self.noise_sub[oy : oy + cam.height, ox : ox + cam.width], dst=out)
        return out


def lens_leaf_overlay(cam: Camera, leaf: LensLeaf, out: Image) -> None:
    """Blend a dark, out-of-focus leaf over the lens into ``out``."""
    small = (cam.width // 4, cam.height // 4)
    diag = math.hypot(*small)
    mask = np.zeros((small[1], small[0]), np.uint8)
    centre = (int(leaf.cx * small[0]), int(leaf.cy * small[1]))
    axes = (max(1, int(0.5 * leaf.length * diag)), max(1, int(0.5 * leaf.width * diag)))
    cv2.ellipse(mask, centre, axes, leaf.angle_deg, 0, 360, 255, -1)
    mask = cv2.GaussianBlur(mask, (0, 0), 2.0)
    alpha = cv2.resize(mask, (cam.width, cam.height), interpolation=cv2.INTER_LINEAR).astype(
        np.float32
    )
    alpha *= leaf.opacity / 255.0
    leaf_bgr = np.array([30, 75, 45], np.float32)
    blended = out.astype(np.float32) * (1 - alpha[:, :, None]) + leaf_bgr * alpha[:, :, None]
    out[:] = np.clip(blended, 0, 255).astype(np.uint8)


def render(
    camera: Camera, pose: CameraWorldPose, field: Field, effects: FrameEffects | None = None
) -> Image:
    """One frame. For many frames of one field, make a ``Renderer`` once and call it."""
    return Renderer(field, camera).render(pose, effects)
