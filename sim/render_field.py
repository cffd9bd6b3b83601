"""The "field" look of the renderer (``[render] look = "field"``): a field as a camera sees it.

Built from the same field as the classic look (``sim.field.Field``: the same plants in the
same places, so the labels and annotations are unchanged) but drawn differently:

- corn leaves are strap-shaped blades (filled polygons: a spine subdivided to 9 points, a
  width that tapers from the collar to a pointed tip, a twist along the blade) with a lighter
  midrib; stalks are green, with darker nodes and brace roots near the ground; soybean
  leaves are trifoliates (three leaflets) on petioles branching from the stem;
- each leaf is lit once, when the field is prepared: shade, or a hard sunfleck (sunlit
  surfaces ``sunfleck_gain`` times brighter than shade, so they clip), Lambert on the blade's
  normal towards the sun, translucent glow for sunlit blades above the camera, specular
  midribs;
- soil with clods in relief, cracks, residue, stones and hard canopy shadow; an equirectangular
  sky panorama with the sun, clouds, tree lines and buildings, world-fixed by azimuth; under a
  closed canopy a leafy ceiling plane with gaps to the sky;
- a camera: auto-exposure with an exposure offset, white balance and gamma drawn per run,
  vignetting, surface detail, motion blur, rolling-shutter skew and wobble, a leaf on the
  lens, sensor noise and JPEG compression.

Everything random here comes from its own generator (seeded by the scenario's seed), so the
classic look's frames stay byte for byte what they were.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera
from cropfollow.rows import horizon_from_gravity
from sim.field import (
    CORN_LEAF,
    CORN_STALK,
    SOY_LEAF,
    TASSEL,
    TEXTURE_PX,
    TEXTURE_RES_M,
    WEED,
    Field,
    sun_strength,
)
from sim.render import (
    BAND_RATIO,
    BEHIND_M,
    LOD_RANGE_M,
    NEAR_M,
    OUTER_ROW_SHARE_CLOSED,
    PRIMITIVE_BUDGET,
    SHIFT,
    VIEW_CLOSED_M,
    VIEW_EARLY_M,
    CameraWorldPose,
    FrameEffects,
    Image,
    LensLeaf,
    ground_frames,
    noise_bank_px,
    warp_ground,
)
from sim.textures import (
    CANOPY_TILE_PX,
    CANOPY_TILE_RES_M,
    DETAIL_TILE_PX,
    PANORAMA_DEG_PER_PX,
    PANORAMA_EL_RANGE_DEG,
    PANORAMA_W_PX,
    canopy_tile,
    detail_tile,
    sky_panorama,
    soil_lit_share,
    soil_tile,
)

SEED_SALT = 0x5EED_F1E1D  # the field look's generator: scenario seed + this
BLADE_POINTS = 9  # spine points of a corn blade after subdivision
LEAFLET_POINTS = 8  # outline points of a soybean leaflet
FAR_SHADE_BAND = 8  # beyond this band shaded surfaces share one shade level
FAR_BAND = 10  # the band at NEAR_M·1.4¹⁰ ≈ 1.2 m: beyond it bands are twice as deep
LINE_WIDTH_STEP = 0.4  # log step of the line-width ladder (classic: 0.27), for fewer calls
SOY_MERGED_FROM_M = 1.2  # along the row beyond this a trifoliate is drawn as one polygon
SOY_TRIFOLIATE_EVERY = 1  # every this many classic leaflets becomes a trifoliate
WEED_LEAF_WIDENING = 3.0  # a weed leaf's width over the classic look's stroke (broadleaf weeds)
DETAIL_MIN_PX = 0.7  # details thinner than this many pixels are not drawn
POLY_ALONE_M = 0.9  # nearer than this, each polygon is filled on its own (no even-odd holes)
CEILING_FROM_EL_DEG = 4.0  # below this the closed canopy ahead is a dense wall of leaves
SKY_FROM_EL_DEG = -0.8  # the panorama replaces the ground above this elevation (≈ 23 m away)
SHADE_LEVELS = (0.45, 0.62, 0.8)  # shaded surfaces: share of their albedo
SUN_LEVELS = (0.8, 1.0)
SOIL_SHADE = (
    0.7  # soil in shade: share of its albedo  # sunlit surfaces: share of (albedo x sunfleck gain)
)
AUTO_EXPOSURE_GREY = 92.0  # the auto-exposure aims at this mean grey level (of 255)
CANOPY_CEILING_SHARE = 0.75  # the closed canopy's ceiling plane at this share of plant height
OPTICS_SIGMA_PX = 0.42  # optical softness (Gaussian σ), a design choice: late corn's texture
# in the middle of the band tests/sim/test_render.py holds (`cropfollow bench render --look field`)
OPTICS_SPREAD = (0.8, 1.2)  # a run's lens: this share of OPTICS_SIGMA_PX
DETAIL_AMOUNT = 0.1  # relative std of the surface detail tile
ROLLING_SHUTTER_STRIPS = 24  # a wobble (period 0.4 frame heights) in this many sheared strips
READOUT_OVER_EXPOSURE = 0.75  # rolling-shutter readout (25 ms) over the blur's 1/30 s exposure
JPEG_QUALITY_SPREAD = 10  # a run's JPEG quality: the scenario's ± this
SUNLIT_PEAK = 1.5  # the brightest sunlit surface, as a multiple of its albedo
MIDRIB_WIDTH_M = 0.008  # a corn midrib's visible width
MIDRIB_MIN_PX = 0.6  # midribs thinner than this many pixels are not drawn

# Row shadows (direct sun through the rows between a ground point and the sun).
SHADOW_PROFILE_PX = 320  # samples of the shadow profile (5 lane widths: 1.2 cm in 0.76 m rows)
SHADOW_PROFILE_ROWS = 2.0  # the profile spans the lane and this many lane widths either side
SHADOW_LEAF_G = 0.5  # leaf projection on a ray (Ross-Nilson G for randomly oriented leaves)
SHADOW_CLUMPING = 0.7  # Nilson clumping index of row crops: leaves bunch on the rows, gaps open
SHADOW_STALK_SLAB_M = 0.06  # lateral spread of a row's stalks (planter scatter and braces)
SHADOW_PENUMBRA_M = 0.02  # shadow edge blur: the sun's 0.53° over a few metres to the leaves
SHADOW_OVERCAST_BLUR_M = 0.15  # extra blur at full overcast: light from the whole sky
SHADOW_MAX_ROWS = 40  # rows beyond the field's own, repeated at its spacing towards the sun
SHADOW_CACHE_SIZE = 512  # rows' shadow profiles kept per renderer (each under 1 kB)
SHADOW_ONE = 64.0  # the shadow map's uint8 value for a factor of 1 (up to 4x brighter)

# Sun in the image. The sun is 10⁴–10⁵ times brighter than the shaded canopy: in view it
# clips and the lens scatters part of its light over the whole frame (veiling glare), blooms
# around it and leaves ghosts of the aperture on the line through the image centre.
SUN_DISC_PX = 3  # radius of the window whose open sky says the sun is visible (≈ 1.3°)
GLARE_VEIL_DN = 38.0  # black level raised by a clear sun in view (of 255; ≈ 15% of full
# scale, as phone and small-robot cameras pointed near a low sun show)
GLARE_CONTRAST = 0.22  # share of the scene's contrast the veil takes (the exposure drops too)
GLARE_OFF_FRAME_DEG = 7.0  # a sun this far outside the frame gives 1/e of the glare: a
# small lens's barrel and front element still catch it, a few tens of degrees away not
GLARE_MIN_STRENGTH = 0.03  # weaker glare is not drawn (a veil of about one grey level)
LEAF_GLOW_SHARE = 0.45  # glare of a sun behind leaves: light through them (corn leaves pass
# 5–10% of sunlight, still far brighter than the shade) and round their edges
GLARE_BLOOM_DEG = 1.8  # the clipped bloom around the disc falls by 1/e over this angle
GLARE_HALO_DEG = 9.0  # the wide halo (scatter in the lens) falls by 1/e over this angle
GLARE_RAY_COUNT = 6  # diffraction spikes of a six-bladed aperture
GHOSTS = ((0.45, 0.035, 0.9), (0.85, 0.06, 0.6), (1.35, 0.1, 0.45))  # (position on the line
# from the sun through the centre, 0 sun, 1 mirrored; radius / image width; brightness)
GHOST_TINTS_BGR = (  # anti-reflection coatings tint ghosts: green, magenta, amber
    np.array([0.55, 1.0, 0.45]),
    np.array([1.0, 0.45, 0.9]),
    np.array([0.4, 0.75, 1.0]),
)
GHOST_GAIN = 0.12  # a ghost's peak over the clipped sun (about 30 grey levels at most)
GLARE_WARM_BELOW_DEG = 15.0  # a sun lower than this is yellow-orange (long path through air)

# Albedos (BGR) of the field look's materials, before light.
ALBEDO_BGR = {
    "corn_leaf": ((30, 120, 55), (28, 108, 62), (40, 138, 80), (50, 140, 120)),
    "soy_leaf": ((30, 125, 60), (38, 140, 75), (45, 150, 95)),
    "stalk": ((55, 150, 100), (70, 160, 115), (80, 140, 130)),
    "node": ((45, 105, 80),),
    "brace": ((110, 135, 170), (140, 155, 180)),
    "tassel": ((110, 180, 200),),
    "weed": ((45, 170, 120), (40, 140, 90)),
    "midrib": ((85, 180, 135),),
}


@dataclass(frozen=True)
class _Lines:
    """Polylines in the world, sorted by s: points (K, N, 3) (point-major, so that per-line
    reductions over the K points are element-wise), width (m), palette index."""

    points: NDArray[np.float32]
    width_m: NDArray[np.float32]
    colour: NDArray[np.int32]
    s: NDArray[np.float64]
    rank: NDArray[np.float32]
    outer: NDArray[np.bool_]
    reach_m: NDArray[np.float64]  # drawn only this far along the row (details), else inf


@dataclass(frozen=True)
class _Polys:
    """Filled outlines in the world, sorted by s, point-major (K, N, 3): an outline point is
    ``pivot + delta``; LOD widening scales ``delta`` about its pivot (the matching spine
    point of a blade, a leaflet's centre)."""

    pivot: NDArray[np.float32]
    delta: NDArray[np.float32]
    centroid: NDArray[np.float32]  # (N, 3), with the radius (m) of a sphere holding the outline
    radius: NDArray[np.float32]
    delta_max: NDArray[np.float32]  # the longest delta (m): how widening grows the sphere
    colour: NDArray[np.int32]
    rib_colour: NDArray[np.int32]  # midrib palette index, -1 for none
    s: NDArray[np.float64]
    rank: NDArray[np.float32]
    outer: NDArray[np.bool_]
    blade: bool  # outline = spine + half-widths, then back along spine − half-widths
    # Drawn from this far along the row up to this far (level of detail between two sets).
    from_m: float = 0.0
    until_m: float = math.inf


class _Palette:
    """Colours by (material, variant, light level), as BGR tuples for cv2."""

    def __init__(self, direct: float, scale: float) -> None:
        self.colours: list[tuple[float, float, float]] = []
        self.index: dict[tuple[str, int, int], int] = {}
        levels = [scale * k for k in (*SHADE_LEVELS, *(direct * s for s in SUN_LEVELS))]
        for name, variants in ALBEDO_BGR.items():
            for v, bgr in enumerate(variants):
                for lvl, k in enumerate(levels):
                    c = np.clip(np.asarray(bgr, np.float32) * k, 0, 255)
                    self.index[(name, v, lvl)] = len(self.colours)
                    self.colours.append(tuple(float(x) for x in c))
        self.levels = len(levels)

    def lookup(
        self, name: str, variant: NDArray[np.int_], level: NDArray[np.int_]
    ) -> NDArray[np.int32]:
        n_var = len(ALBEDO_BGR[name])
        base = self.index[(name, 0, 0)]
        v = np.clip(variant, 0, n_var - 1)
        return (base + v * self.levels + np.clip(level, 0, self.levels - 1)).astype(np.int32)


def _subdivide(spine: NDArray[np.float64]) -> NDArray[np.float64]:
    """One step of the 4-point scheme: (N, 5, 3) → (N, 9, 3), a smooth arch through the points."""
    p = np.concatenate(
        [2 * spine[:, :1] - spine[:, 1:2], spine, 2 * spine[:, -1:] - spine[:, -2:-1]], 1
    )
    mids = (-p[:, :-3] + 9 * p[:, 1:-2] + 9 * p[:, 2:-1] - p[:, 3:]) / 16.0
    out = np.empty((len(spine), 2 * spine.shape[1] - 1, 3))
    out[:, ::2] = spine
    out[:, 1::2] = mids
    return out


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


class FieldRenderer:
    """Draws one field in the field look for one camera (``sim.render.Renderer`` delegates)."""

    def __init__(self, field: Field, camera: Camera) -> None:
        self.field = field
        self.camera = camera
        sc = field.scenario
        spec = sc.render
        rng = np.random.default_rng(sc.seed + SEED_SALT)
        light = sc.lighting
        self.sun = sun_strength(sc)
        self.direct = 1.0 + (spec.sunfleck_gain - 1.0) * self.sun
        self.closed = sc.canopy_closed
        self.view_m = VIEW_CLOSED_M if self.closed else VIEW_EARLY_M
        el, az = (
            math.radians(max(light.sun_elevation_deg, 1.0)),
            math.radians(light.sun_azimuth_deg),
        )
        self.sun_dir = np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        # Scene radiance is drawn in 8 bits with sunlit surfaces up to SUNLIT_PEAK x their
        # albedo, so shade sits 1/direct below; the camera's exposure then decides what clips.
        self.scale = SUNLIT_PEAK / self.direct
        self.palette = _Palette(self.direct, self.scale)
        self.colours = self.palette.colours
        self._build_geometry(rng)
        shade = self.scale * SOIL_SHADE * (1.0 - 0.3 * light.canopy_darkness)
        self.soil = soil_tile(sc, rng, TEXTURE_PX, TEXTURE_RES_M, shade, self.direct)
        self.panorama = sky_panorama(sc, rng, self.sun)
        self.canopy = (
            canopy_tile(rng, self.scale * SHADE_LEVELS[1], self.direct) if self.closed else None
        )
        far = np.asarray(ALBEDO_BGR["corn_leaf"][0]) * self.scale * SHADE_LEVELS[0]
        self.far_canopy_img = np.empty((camera.height, camera.width, 3), np.uint8)
        self.far_canopy_img[:] = np.clip(far, 0, 255).astype(np.uint8)
        self.top_fill = np.empty_like(self.far_canopy_img)  # above the ground: the sky's top
        self.top_fill[:] = self.panorama[0, 0]
        self.detail = detail_tile(rng, DETAIL_AMOUNT)
        # Rays through an eighth-resolution grid of pixel centres, for the sky lookup (smooth).
        qw, qh = (camera.width + 7) // 8, (camera.height + 7) // 8
        xs = (np.arange(qw) + 0.5) * camera.width / qw - 0.5
        ys = (np.arange(qh) + 0.5) * camera.height / qh - 0.5
        gx, gy = np.meshgrid(xs, ys)
        self.rays = np.stack(
            [(gx - camera.cx) / camera.fx, (gy - camera.cy) / camera.fy, np.ones_like(gx)], axis=2
        ).reshape(-1, 3)
        self.quarter = (qw, qh)
        yy, xx = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float32)
        r2 = ((xx - camera.cx) / camera.cx) ** 2 + ((yy - camera.cy) / camera.cx) ** 2
        vig = np.clip(1.0 - spec.vignetting * 0.5 * r2, 0.05, 1.0)
        # Per run: how this camera meters, balances and compresses.
        self.exposure = 2.0 ** (spec.exposure_ev + spec.exposure_ev_jitter * rng.standard_normal())
        wb = np.clip(1.0 + spec.white_balance_jitter * rng.standard_normal(2), 0.6, 1.4)
        self.wb_bgr = np.array([wb[0], 1.0, wb[1]])
        self.gamma = float(
            np.clip(spec.gamma + spec.gamma_jitter * rng.standard_normal(), 0.4, 2.5)
        )
        # The tone curve x ↦ 255·(x/255)^(1/γ) is a power law, so it commutes with every gain:
        # tone(g·v·w·d·x) = (g·w)^(1/γ)·v^(1/γ)·d^(1/γ)·tone(x). It is applied once, here, to
        # what the scene is drawn from (palette, textures, surface detail, vignetting), and a
        # frame's camera is one saturating multiply (vignetting x white balance x exposure;
        # the saturation is the clip) instead of a multiply and a lookup per pixel.
        inv = 1.0 / self.gamma
        levels = np.arange(256, dtype=np.float64) / 255.0
        tone_lut = np.rint(255.0 * levels**inv).astype(np.uint8)
        self.colours = [
            tuple(float(x) for x in 255.0 * (np.asarray(c) / 255.0) ** inv) for c in self.colours
        ]
        self.soil = cv2.LUT(self.soil, tone_lut)
        self.panorama = cv2.LUT(self.panorama, tone_lut)
        if self.canopy is not None:  # black (the gaps to the sky) stays black
            self.canopy = cv2.LUT(self.canopy, tone_lut)
        self.far_canopy_img = cv2.LUT(self.far_canopy_img, tone_lut)
        self.top_fill = cv2.LUT(self.top_fill, tone_lut)
        self.detail = np.clip(
            np.rint(128.0 * (self.detail.astype(np.float64) / 128.0) ** inv), 0, 255
        ).astype(np.uint8)
        self.wb_max = float(self.wb_bgr.max())
        self.vignette_wb = np.rint(
            (vig[:, :, None] * (self.wb_bgr / self.wb_max)) ** inv * 255
        ).astype(np.uint8)
        self.vignette_sample = (vig[::6, ::6, None] ** inv).astype(np.float32)
        q = spec.jpeg_quality
        self.jpeg_quality = (
            int(np.clip(q + rng.integers(-JPEG_QUALITY_SPREAD, JPEG_QUALITY_SPREAD + 1), 10, 100))
            if q > 0
            else 0
        )
        self.optics_sigma_px = OPTICS_SIGMA_PX * float(rng.uniform(*OPTICS_SPREAD))
        self.noise_bank = noise_bank_px(camera.width, camera.height)
        noise = rng.standard_normal((self.noise_bank[1], self.noise_bank[0], 3)).astype(np.float32)
        noise *= sc.camera.noise_std
        self.noise_add = np.clip(noise, 0, 255).astype(np.uint8)
        self.noise_sub = np.clip(-noise, 0, 255).astype(np.uint8)
        self.f_mean = 0.5 * (camera.fx + camera.fy)
        prim = field.primitives
        density = len(prim.s) / max(float(prim.s[-1] - prim.s[0]), 1.0) if len(prim.s) else 1.0
        self.lod_full_m = float(np.clip(PRIMITIVE_BUDGET / (3.0 * density), *LOD_RANGE_M))
        # How far along the row each primitive is drawn, LOD and detail culling in one number.
        self.line_reach = [self._reach(x.rank, x.outer, x.reach_m) for x in self.lines]
        self.poly_reach = [np.minimum(self._reach(x.rank, x.outer), x.until_m) for x in self.polys]
        self.frustum = _frustum_planes(camera)
        # The sun at its true elevation (the leaves' light takes at least 1°) for the glare.
        el_true = math.radians(light.sun_elevation_deg)
        self.sun_dir_true = np.array(
            [math.cos(el_true) * math.cos(az), math.cos(el_true) * math.sin(az), math.sin(el_true)]
        )
        self.sun_power = 1.0 - light.overcast  # an overcast sun is a bright patch, not a disc
        self.glare_colour = glare_bgr(light.sun_elevation_deg)
        self.glare_sprites: tuple[Image, list[Image]] | None = None  # made when first needed
        self.foliage = row_foliage(field)
        self.soil_lit_share = soil_lit_share(sc)
        # Rows' shadow profiles by lane (see _lane): a field has a few dozen lane widths and,
        # in bends, directions (0.5° apart); at most SHADOW_CACHE_SIZE are kept.
        self.shadow_cache: dict[tuple, tuple] = {}
        self.sun_clear_cache: dict[tuple, tuple[NDArray[np.float64], float, float]] = {}
        # Switches for comparisons (tests, studies): both on in every frame otherwise.
        self.glare_on = True
        self.row_shadows_on = True
        self.last_glare = 0.0  # the last frame's glare strength (see _glare)

    # -- geometry, once per field ----------------------------------------------------------

    def _level(
        self, lit: NDArray[np.bool_], lambert: NDArray[np.float64], rng: np.random.Generator
    ) -> NDArray[np.int_]:
        """Light level per surface: a shade level, or a sun level by its Lambert factor."""
        shade = rng.integers(0, len(SHADE_LEVELS), len(lit))
        sunny = len(SHADE_LEVELS) + np.clip(
            (lambert * len(SUN_LEVELS)).astype(int), 0, len(SUN_LEVELS) - 1
        )
        return np.where(lit, sunny, shade)

    def _build_geometry(self, rng: np.random.Generator) -> None:
        field = self.field
        sc = field.scenario
        prim = field.primitives
        outer = (prim.row != field.left_row) & (prim.row != field.right_row) & (prim.row >= 0)
        col = prim.colour
        pal = self.palette
        lines: list[tuple] = []
        polys: list[tuple] = []
        height = sc.crop.plant_height_m
        cam_z = sc.camera.height_m

        f_px = 0.5 * (self.camera.fx + self.camera.fy)

        def add_lines(pts, width, colour, idx, detail: bool = False) -> None:
            # Details (nodes, stripes, roots, petioles) are dropped where they would be thinner
            # than DETAIL_MIN_PX: beyond this distance along the row.
            w = np.broadcast_to(np.asarray(width, np.float64), (len(pts),))
            reach = f_px * w / DETAIL_MIN_PX if detail else np.full(len(pts), np.inf)
            lines.append((pts, w, colour, prim.s[idx], prim.lod_rank[idx], outer[idx], reach))

        # Stalks and soybean stems: green, with a lit stripe on the sun's side.
        stalk = np.nonzero(np.isin(col, CORN_STALK))[0]
        if len(stalk):
            pts = prim.points[stalk].astype(np.float64)
            low = col[stalk] == CORN_STALK[2]  # late corn's lowest segment, in the shade
            variant = np.where(low, 2, rng.integers(0, 2, len(stalk)))
            lit = rng.random(len(stalk)) < (0.35 * self.sun if self.closed else 0.8 * self.sun)
            lit &= ~low
            add_lines(
                pts,
                prim.width_m[stalk],
                pal.lookup("stalk", variant, np.where(lit, len(SHADE_LEVELS), 2)),
                stalk,
            )
            side = _unit(
                np.cross(np.array([0.0, 0.0, 1.0]), np.cross(self.sun_dir, [0.0, 0.0, 1.0]))
            )
            off = np.asarray(side if np.isfinite(side).all() else [0.0, 1.0, 0.0])
            stripe = pts + (0.3 * prim.width_m[stalk, None, None] * off[None, None, :])
            if sc.crop.kind == "corn":
                add_lines(
                    stripe,
                    prim.width_m[stalk] * 0.3,
                    pal.lookup("stalk", np.ones(len(stalk), int), np.where(lit, 3, 2)),
                    stalk,
                    detail=True,
                )
                # Nodes every ~0.18 m: a short dark band across the stalk.
                a, b = pts[:, 0], pts[:, -1]
                length = np.linalg.norm(b - a, axis=1)
                per = np.maximum((length / 0.18).astype(int), 1)
                k = int(per.max())
                t = (np.arange(k) + 0.6)[None, :] * 0.18 / np.maximum(length[:, None], 1e-6)
                ok = t < 1.0
                which, j = np.nonzero(ok)
                centre = a[which] + (b - a)[which] * t[which, j][:, None]
                half = 0.7 * prim.width_m[stalk][which]
                across = rng.uniform(0, np.pi, len(which))
                d = (
                    np.column_stack([np.cos(across), np.sin(across), np.zeros(len(which))])
                    * half[:, None]
                )
                node_pts = np.stack([centre - d, centre, centre + d], axis=1)
                nodes_idx = stalk[which]
                add_lines(
                    node_pts,
                    np.full(len(which), 0.012, np.float32),
                    pal.lookup("node", np.zeros(len(which), int), np.ones(len(which), int)),
                    nodes_idx,
                    detail=True,
                )
                if sc.crop.growth_stage != "early":
                    # Brace roots: from 4–15 cm up the stalk's base to the ground around it.
                    base_i = np.nonzero(a[:, 2] < 0.01)[0]  # the stalks' lowest segments
                    m = 5
                    which = np.repeat(base_i, m)
                    ang = rng.uniform(0, 2 * np.pi, len(which))
                    top = a[which] + np.column_stack(
                        [np.zeros((len(which), 2)), rng.uniform(0.04, 0.15, len(which))]
                    )
                    reach = rng.uniform(0.05, 0.12, len(which))
                    foot = a[which] + np.column_stack(
                        [reach * np.cos(ang), reach * np.sin(ang), np.zeros(len(which))]
                    )
                    knee = 0.5 * (top + foot) + np.array([0.0, 0.0, 0.02])
                    root_pts = np.stack([top, knee, foot], axis=1)
                    add_lines(
                        root_pts,
                        np.full(len(which), 0.007, np.float32),
                        pal.lookup("brace", rng.integers(0, 2, len(which)), np.full(len(which), 1)),
                        stalk[which],
                        detail=True,
                    )
        for kind, name in ((np.array([TASSEL]), "tassel"),):
            idx = np.nonzero(np.isin(col, kind))[0]
            if len(idx):
                lit = rng.random(len(idx)) < self.sun * 0.7
                add_lines(
                    prim.points[idx].astype(np.float64),
                    prim.width_m[idx],
                    pal.lookup(
                        name,
                        rng.integers(0, 2, len(idx)),
                        np.where(lit, len(SHADE_LEVELS), 2),
                    ),
                    idx,
                )

        # Corn blades, and weeds' leaves as short, broad blades.
        blade = np.nonzero(np.isin(col, CORN_LEAF) | np.isin(col, WEED))[0]
        if len(blade):
            weed = np.isin(col[blade], WEED)
            spine = _subdivide(prim.points[blade].astype(np.float64))
            n = len(blade)
            tangent = _unit(np.gradient(spine, axis=1))
            side = _unit(np.cross(np.array([0.0, 0.0, 1.0]), tangent))
            twist = (
                rng.normal(0, 0.35, (n, 1))
                + rng.normal(0, 0.9, (n, 1)) * np.linspace(0, 1, BLADE_POINTS)[None, :]
            )
            up = np.cross(tangent, side)
            side = side * np.cos(twist)[..., None] + up * np.sin(twist)[..., None]
            t = np.linspace(0.0, 1.0, BLADE_POINTS)
            profile = (0.45 + 0.55 * np.sin(0.5 * np.pi * np.minimum(t / 0.3, 1.0))) * (
                1 - t**2
            ) ** 0.6
            width = prim.width_m[blade] * np.where(weed, WEED_LEAF_WIDENING, 1.0)
            half = 0.5 * width[:, None, None] * profile[None, :, None] * side
            outline = np.concatenate([spine + half, (spine - half)[:, ::-1]], axis=1)
            normal = _unit(np.cross(tangent, side)).mean(axis=1)
            lambert = np.abs(_unit(normal) @ self.sun_dir)
            z_frac = np.clip(spine[:, 0, 2] / max(height, 1e-3), 0, 1)
            p_lit = self.sun * (
                np.clip(z_frac, 0.1, 1.0) ** 2 * 0.55 + 0.05 if self.closed else 0.75
            )
            lit = rng.random(n) < p_lit
            level = self._level(lit, lambert, rng)
            # Sunlit blades above the camera are seen from below: light through them.
            translucent = lit & (spine[:, 2, 2] > cam_z + 0.3)
            level = np.where(translucent, len(SHADE_LEVELS) + len(SUN_LEVELS) - 1, level)
            yellow = rng.random(n) < 0.05
            variant = np.where(yellow, 3, np.where(translucent, 2, rng.integers(0, 3, n)))
            colour = np.where(
                weed,
                pal.lookup("weed", rng.integers(0, 2, n), np.minimum(level, len(SHADE_LEVELS))),
                pal.lookup("corn_leaf", variant, level),
            )
            rib_level = np.where(lit, level, np.minimum(level + 1, len(SHADE_LEVELS) - 1))
            rib = np.where(weed, -1, pal.lookup("midrib", np.zeros(n, int), rib_level))
            polys.append(
                (
                    outline,
                    spine,
                    colour,
                    rib,
                    prim.s[blade],
                    prim.lod_rank[blade],
                    outer[blade],
                    True,
                    0.0,
                    math.inf,
                )
            )

        # Soybean trifoliates: classic leaflet primitives become a petiole and three leaflets.
        soy = np.nonzero(np.isin(col, SOY_LEAF))[0]
        soy = soy[np.arange(len(soy)) % SOY_TRIFOLIATE_EVERY == 0]
        if len(soy):
            pts = prim.points[soy].astype(np.float64)
            n = len(soy)
            centre = pts[:, SPINE_MID]
            d = _unit(pts[:, -1] - pts[:, 0])
            length = np.linalg.norm(pts[:, -1] - pts[:, 0], axis=1) * 0.95
            # Petiole: from the nearest stem of its row (the plant base below, raised) to the leaf.
            stem_top = centre.copy()
            stem_top[:, :2] -= d[:, :2] * length[:, None] * 0.6
            stem_top[:, 2] = np.maximum(centre[:, 2] * 0.7, 0.02)
            petiole = np.stack([stem_top, 0.5 * (stem_top + centre) + [0, 0, 0.01], centre], axis=1)
            add_lines(
                petiole,
                np.full(n, 0.003, np.float32),
                pal.lookup("stalk", np.zeros(n, int), np.full(n, 2)),
                soy,
                detail=True,
            )
            side = _unit(np.cross(np.array([0.0, 0.0, 1.0]), d))
            tilt = rng.normal(0, 0.35, (n, 1))
            up = np.array([0.0, 0.0, 1.0])
            u = np.linspace(0, 2 * np.pi, LEAFLET_POINTS, endpoint=False)
            outlines, centres, cols = [], [], []
            lit = rng.random(n) < (0.8 * self.sun)
            for k, ang in enumerate((0.0, 1.25, -1.25)):
                ca, sa = math.cos(ang), math.sin(ang)
                dk = _unit(d * ca + side * sa + up * tilt * 0.5)
                sk = _unit(np.cross(up, dk))
                a_len = 0.5 * length * (1.0 if k == 0 else 0.85)
                b_len = a_len * 0.55
                ck = centre + dk * a_len[:, None] * (1.05 if k == 0 else 0.95)
                ring = (
                    ck[:, None, :]
                    + np.cos(u)[None, :, None] * (a_len[:, None, None] * dk[:, None, :])
                    + np.sin(u)[None, :, None]
                    * (b_len[:, None, None] * sk[:, None, :])
                    * (0.7 + 0.3 * np.cos(u))[None, :, None]
                )
                ring[:, :, 2] = np.maximum(ring[:, :, 2], 0.005)
                outlines.append(ring)
                centres.append(np.repeat(ck[:, None, :], LEAFLET_POINTS, axis=1))
                normal = _unit(np.cross(dk, sk))
                lambert = np.abs(normal @ self.sun_dir)
                level = self._level(lit, lambert, rng)
                cols.append(pal.lookup("soy_leaf", rng.integers(0, 3, n), level))
            leaflets = (
                np.concatenate(outlines),
                np.concatenate(centres),
                np.concatenate(cols),
                np.full(3 * n, -1, np.int32),
                np.tile(prim.s[soy], 3),
                np.tile(prim.lod_rank[soy], 3),
                np.tile(outer[soy], 3),
                False,
            )
            # Far away a trifoliate is one polygon: the outer halves of its three leaflets
            # (right, middle, left; each tip-side half, u = 270°…90°) and its centre, in the
            # middle leaflet's colour — a third of the polygons where leaflets are a few pixels.
            half = [6, 7, 0, 1, 2]
            clover = np.concatenate(
                [outlines[2][:, half], outlines[0][:, half], outlines[1][:, half], centre[:, None]],
                axis=1,
            )
            merged = (
                clover,
                np.repeat(centre[:, None, :], clover.shape[1], axis=1),
                cols[0],
                np.full(n, -1, np.int32),
                prim.s[soy],
                prim.lod_rank[soy],
                outer[soy],
                False,
            )
            polys.append((*leaflets, 0.0, SOY_MERGED_FROM_M))
            polys.append((*merged, SOY_MERGED_FROM_M, math.inf))

        # One set of polylines (padded to the longest by repeating their last point), so that a
        # frame slices, projects and groups them all at once.
        k = max(x[0].shape[1] for x in lines)
        padded = [
            np.concatenate([x[0], np.repeat(x[0][:, -1:], k - x[0].shape[1], axis=1)], axis=1)
            for x in lines
        ]
        merged = [
            np.concatenate(padded),
            *(np.concatenate([x[i] for x in lines]) for i in range(1, 7)),
        ]
        self.lines = [_sorted_lines(*merged)]
        self.polys = [_sorted_polys(*x) for x in polys]

    # -- layers -----------------------------------------------------------------------------

    def _ground(self, r, c, lane: tuple[float, float, float], top: int, out: Image) -> None:
        """The soil tile on the ground plane (as ``sim.render.warp_ground``) with the rows'
        shadows: a factor by lateral offset in the lane frame at the camera, warped onto the
        same half-resolution ground before it is scaled up. Surface detail goes on after."""
        cam = self.camera
        shadow = self._row_shadow(*lane) if self.row_shadows_on else None
        if shadow is None or top >= cam.height:
            warp_ground(self.soil, cam, r, c, top, out)
            return
        g = ground_frames(cam, r, c, top)
        world_from_tex, image_from_world, to_half = g.world_from_tex, g.image_from_world, g.to_half
        half_w, half_h = g.half_size
        small = cv2.warpPerspective(
            self.soil,
            to_half @ image_from_world @ world_from_tex,
            (half_w, half_h),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_WRAP,
        )
        # Half-resolution pixel → ground point (X, Y) → lateral offset n in the lane frame at
        # the camera (origin (x0, y0), heading h; left +) → profile texel (n − n0)/dn.
        profile, n0, dn, (x0, y0, heading) = shadow
        sh, ch = math.sin(heading), math.cos(heading)
        to_texel = np.array(
            [[-sh / dn, ch / dn, (x0 * sh - y0 * ch - n0) / dn], [0, 0, 0.5], [0, 0, 1.0]]
        )
        # The factor map at half the ground's resolution again (shadows are soft: a map pixel
        # is about 1 cm of lane near the camera), one channel, then scaled up and made BGR.
        q_w, q_h = (half_w + 1) // 2, (half_h + 1) // 2
        qx, qy = half_w / q_w, half_h / q_h  # quarter pixel centre → half-resolution pixel
        half_from_quarter = np.array([[qx, 0, 0.5 * qx - 0.5], [0, qy, 0.5 * qy - 0.5], [0, 0, 1]])
        texel_from_pixel = to_texel @ np.linalg.inv(to_half @ image_from_world) @ half_from_quarter
        quarter = cv2.warpPerspective(
            profile,
            texel_from_pixel,
            (q_w, q_h),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        factor = cv2.cvtColor(
            cv2.resize(quarter, (half_w, half_h), interpolation=cv2.INTER_LINEAR),
            cv2.COLOR_GRAY2BGR,
        )
        cv2.multiply(small, factor, dst=small, scale=1.0 / SHADOW_ONE)
        cv2.resize(
            small, (cam.width, cam.height - top), dst=out[top:], interpolation=cv2.INTER_LINEAR
        )

    def _lane(self, s_cam: float, heading: float) -> tuple[tuple[int, int], float, float]:
        """The lane at ``s_cam`` for the rows' shadows: (cache key, right row's offset, lane
        width). The rows beyond stand at the lane's width (the row spacing, as it is here) on
        either side, and shadows are computed relative to the right row, so they change only
        when the lane's width does by 1 cm or the rows' direction by 0.5° (about 1 cm of a
        2 m shadow; under a twentieth of a shadow band's width either way)."""
        field = self.field
        right = field.row_offset_at(field.right_row, s_cam)
        width = field.row_offset_at(field.left_row, s_cam) - right
        key = (round(heading / math.radians(0.5)), round(width / 0.01))
        return key, right, 0.01 * key[1]

    def _row_shadow(self, s_cam: float, x0: float, y0: float, heading: float):
        """The ground's light across the rows at ``s_cam``, as a factor on the soil tile:
        (profile (2, N) uint8 with SHADOW_ONE = 1, n0, dn, lane frame), or None without
        sun. The tile's light is shade + direct sun on its sunflecks (share p); with the rows'
        shadow the direct sun reaching the ground at n is T(n) (``direct_sun_share``), so the
        tile is scaled by (1 + (D − 1)·T(n)) / (1 + (D − 1)·p): darker where the rows stand
        between the ground and the sun, brighter where it comes in under the leaves."""
        light = self.field.scenario.lighting
        gain = self.direct - 1.0  # direct over shade light, less one: 0 fully overcast
        if gain < 0.02:
            return None
        key, right, spacing = self._lane(s_cam, heading)
        if key in self.shadow_cache:
            profile, n0, dn = self.shadow_cache[key]
            return profile, n0 + right, dn, (x0, y0, heading)
        rows = spacing * np.arange(-1.0, 3.0)
        n0 = -SHADOW_PROFILE_ROWS * spacing
        n1 = (1.0 + SHADOW_PROFILE_ROWS) * spacing
        dn = (n1 - n0) / (SHADOW_PROFILE_PX - 1)
        n = n0 + dn * np.arange(SHADOW_PROFILE_PX)
        across = math.radians(light.sun_azimuth_deg) - heading
        share = direct_sun_share(n, rows, self.foliage, light.sun_elevation_deg, across)
        blur_m = SHADOW_PENUMBRA_M + SHADOW_OVERCAST_BLUR_M * light.overcast
        share = cv2.GaussianBlur(share[None, :], (0, 1), blur_m / dn)[0]
        factor = (1.0 + gain * share) / (1.0 + gain * self.soil_lit_share)
        # The tile was drawn through the tone curve, which commutes with gains: factor^(1/γ).
        level = np.clip(np.rint(SHADOW_ONE * factor ** (1.0 / self.gamma)), 0, 255)
        profile = np.ascontiguousarray(
            np.broadcast_to(level.astype(np.uint8)[None, :], (2, len(n)))
        )
        if len(self.shadow_cache) >= SHADOW_CACHE_SIZE:
            self.shadow_cache.clear()
        self.shadow_cache[key] = (profile, n0, dn)
        return profile, n0 + right, dn, (x0, y0, heading)

    def _sky(
        self, r, c, yaw: float, out: Image, sun_win: tuple[int, int, int, int] | None = None
    ) -> tuple[Image, NDArray[np.uint8], NDArray[np.bool_] | None] | None:
        """The panorama where rays rise above SKY_FROM_EL_DEG; the canopy ceiling over it.
        With ``sun_win`` (rows y0:y1, columns x0:x1 around the sun's pixel) also where in that
        window the sky is open (no ceiling leaf, no wall of leaves), else None."""
        cam = self.camera
        world = self.rays @ r  # camera → world (r is orthonormal: rᵀ applied to row vectors)
        cy, sy = math.cos(-yaw), math.sin(-yaw)
        xr = world[:, 0] * cy - world[:, 1] * sy
        yr = world[:, 0] * sy + world[:, 1] * cy
        az = np.degrees(np.arctan2(yr, xr) + yaw)
        el = np.degrees(np.arctan2(world[:, 2], np.hypot(world[:, 0], world[:, 1])))
        qw, qh = self.quarter
        # Continuous across the frame (the seam at ±180° from the yaw is behind the camera);
        # the lookup wraps around 360° by itself.
        mx = ((az + 180.0) / PANORAMA_DEG_PER_PX - 0.5).reshape(qh, qw)
        mx -= math.floor(float(mx.min()) / PANORAMA_W_PX) * PANORAMA_W_PX
        rows = self.panorama.shape[0]
        my = np.clip((PANORAMA_EL_RANGE_DEG[1] - el) / PANORAMA_DEG_PER_PX - 0.5, 0, rows - 1)
        my = my.reshape(qh, qw)
        el_map = el.reshape(qh, qw)
        # Only the image rows down to the lowest one that sees sky need the lookup.
        seen = np.nonzero((el_map > SKY_FROM_EL_DEG).any(axis=1))[0]
        if len(seen) == 0:
            return None
        q_rows = min(qh, int(seen[-1]) + 2)
        rows_px = min(cam.height, q_rows * cam.height // qh)
        # Upsample only the grid rows these image rows interpolate from (one more below):
        # at the same scale, the same lookup a full-frame resize gives.
        q_in = min(qh, q_rows + 1)
        size = (cam.width, q_in * cam.height // qh)
        big_x, big_y, big_el = (
            cv2.resize(
                np.ascontiguousarray(m[:q_in], np.float32), size, interpolation=cv2.INTER_LINEAR
            )[:rows_px]
            for m in (mx, my, el_map)
        )
        mask = (big_el > SKY_FROM_EL_DEG).view(np.uint8)
        # Nearest texel: the panorama's texels are about a pixel (0.35° against 0.3–0.4° per pixel)
        # and the optics soften the frame later; a quarter of a bilinear lookup's time.
        sky = cv2.remap(self.panorama, big_x, big_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_WRAP)
        win = None
        if sun_win is not None and sun_win[1] <= rows_px:
            y0, y1, x0, x1 = sun_win
            win = sky[y0:y1, x0:x1].copy()
        if self.canopy is not None:
            self._ceiling(r, c, big_el, sky)
        cv2.copyTo(sky, mask, out[:rows_px])
        clear = None
        if win is not None and sun_win is not None:
            y0, y1, x0, x1 = sun_win
            clear = (sky[y0:y1, x0:x1] == win).all(axis=2) & (mask[y0:y1, x0:x1] > 0)
        return sky, mask, clear

    def _ceiling(self, r, c, el: NDArray[np.float32], sky: Image) -> None:
        cam = self.camera
        z = CANOPY_CEILING_SHARE * self.field.scenario.crop.plant_height_m
        tile_m = CANOPY_TILE_PX * CANOPY_TILE_RES_M
        ox = math.floor(c[0] / tile_m) * tile_m
        oy = math.floor(c[1] / tile_m) * tile_m
        world_from_tex = np.array(
            [[CANOPY_TILE_RES_M, 0, ox], [0, CANOPY_TILE_RES_M, oy], [0, 0, 1.0]]
        )
        # World (X, Y, z) → camera: r (p − c) = r₁X + r₂Y + (r₃ z − r c).
        h = cam.K @ np.column_stack([r[:, 0], r[:, 1], r[:, 2] * z - r @ c]) @ world_from_tex
        # Half resolution is plenty for leaves overhead; black texels are the gaps to the sky.
        half = (cam.width // 2, cam.height // 2)
        to_half = np.diag([half[0] / cam.width, half[1] / cam.height, 1.0])
        rows = sky.shape[0]
        # Only the half-resolution rows that the sky's rows come from; scaled up by exactly 2.
        half_rows = min(half[1], (rows * half[1] + cam.height - 1) // cam.height)
        small = cv2.warpPerspective(
            self.canopy,
            to_half @ h,
            (half[0], half_rows),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_WRAP,
        )
        layer = cv2.resize(
            small,
            (cam.width, half_rows * cam.height // half[1]),
            interpolation=cv2.INTER_NEAREST,
        )[:rows]
        # Only above the horizon does the camera see the ceiling's underside; towards the
        # horizon the canopy ahead is a dense wall of leaves.
        above = el > CEILING_FROM_EL_DEG
        cv2.copyTo(self.far_canopy_img[:rows], (~above).view(np.uint8), sky)
        leafy = cv2.cvtColor(layer, cv2.COLOR_BGR2GRAY)  # > 0 where a leaf is
        cv2.copyTo(np.ascontiguousarray(layer), leafy, sky)

    def _project(self, pts: NDArray[np.float32], r32, c32):
        """Point-major (K, N, 3) world points → u, v, depth, each (K, N)."""
        cam = self.camera
        k, n = pts.shape[:2]
        local = (pts.reshape(-1, 3) - c32) @ r32.T
        z = local[:, 2]
        zc = np.maximum(z, NEAR_M)
        u = np.clip(cam.fx * local[:, 0] / zc + cam.cx, -4000, 4000).reshape(k, n)
        v = np.clip(cam.fy * local[:, 1] / zc + cam.cy, -4000, 4000).reshape(k, n)
        return u, v, z.reshape(k, n)

    def _reach(self, rank, outer, detail_m=None) -> NDArray[np.float64]:
        """Distance along the row (m) within which a primitive is drawn.

        Level of detail draws a primitive of LOD rank ρ at distance a when ρ < m·min(1, (L/a)²)
        (m: the outer rows' share under a closed canopy, else 1), i.e. when ρ < m and
        a < L·√(m/ρ); details are also cut at their own reach. Precomputed, a frame needs one
        comparison per primitive."""
        m = np.where(outer, OUTER_ROW_SHARE_CLOSED, 1.0) if self.closed else np.ones(len(rank))
        rank = np.asarray(rank, np.float64)
        with np.errstate(divide="ignore"):
            lod = np.where(rank < m, self.lod_full_m * np.sqrt(m / rank), -1.0)
        lod = np.where(lod > 1e-3, lod, -1.0)
        return lod if detail_m is None else np.minimum(lod, detail_m)

    def _share(self, ahead: NDArray[np.float64], outer) -> NDArray[np.float64]:
        share = np.minimum(1.0, (self.lod_full_m / np.maximum(ahead, 1e-3)) ** 2)
        if self.closed:
            share = np.where(outer, share * OUTER_ROW_SHARE_CLOSED, share)
        return share

    def _slice(self, s: NDArray[np.float64], outer, reach, s_cam: float, from_m: float = 0.0):
        """Indices of the primitives drawn from s_cam, and their LOD share."""
        i0, i1 = np.searchsorted(s, [s_cam - BEHIND_M, s_cam + self.view_m])
        if i1 <= i0:
            return None
        ahead = np.abs(s[i0:i1] - s_cam)
        drawn = ahead < reach[i0:i1]
        if from_m > 0.0:
            drawn &= ahead >= from_m
        keep = np.nonzero(drawn)[0]
        return i0 + keep, self._share(ahead[keep], outer[i0 + keep])

    def _far_shade(self, colour: NDArray[np.int32], band: NDArray[np.int64]) -> NDArray[np.int64]:
        """Palette indices, the shade levels merged into the middle one in bands beyond
        FAR_SHADE_BAND: fewer colours there, so fewer draw groups (sunlit levels stay)."""
        far = band > FAR_SHADE_BAND
        if not far.any():
            return colour
        levels = self.palette.levels  # index = material base + variant·levels + level
        level = colour % levels
        shade = far & (level < len(SHADE_LEVELS))
        return np.where(shade, colour - level + 1, colour)

    def _plants(self, r, c, s_cam: float, out: Image) -> None:
        # Every group (a depth band, a line width or near/far, a colour) becomes one draw call;
        # all per-group values are computed array-wise so that the loop that draws holds
        # nothing but the calls (a frame has 100–400 of them: Python overhead dominates).
        cam = self.camera
        r32, c32 = r.astype(np.float32), c.astype(np.float32)
        scale = float(1 << SHIFT)
        log_band = math.log(BAND_RATIO)
        bands: list[NDArray[np.int64]] = []  # per group: depth band
        layers: list[NDArray[np.int64]] = []  # per group: 0 lines, 1 polygons, 2 midribs
        draws: list[tuple[int, NDArray[np.int32], int, int]] = []  # (kind, points, colour, extra)
        for lines, reach in zip(self.lines, self.line_reach, strict=True):
            got = self._slice(lines.s, lines.outer, reach, s_cam)
            if got is None or len(got[0]) == 0:
                continue
            idx, share = got
            u, v, z = self._project(np.take(lines.points, idx, axis=1), r32, c32)
            zpos = np.maximum(z.mean(axis=0), NEAR_M)
            raw = np.maximum(self.f_mean * lines.width_m[idx] / np.sqrt(share) / zpos, 1.0)
            thick = np.minimum(
                np.rint(np.exp(np.rint(np.log(raw) / LINE_WIDTH_STEP) * LINE_WIDTH_STEP)), 80
            ).astype(np.int64)
            vis = _visible(u, v, z, thick, cam)
            if not vis.any():
                continue
            band = _band(zpos[vis], log_band)
            colour = self._far_shade(lines.colour[idx][vis], band)
            key = (band << 40) | (thick[vis] << 16) | colour
            order = np.argsort(key, kind="stable")
            key = key[order]
            keep = np.nonzero(vis)[0][order]
            fixed = _fixed(np.take(u, keep, axis=1), np.take(v, keep, axis=1), scale)
            starts, ends = _runs(key)
            first = key[starts]
            bands.append(first >> 40)
            layers.append(np.zeros(len(starts), np.int64))
            draws.extend(
                (DRAW_LINE, fixed[a:b], col, th)
                for a, b, col, th in zip(
                    starts.tolist(),
                    ends.tolist(),
                    (first & 0xFFFF).tolist(),
                    ((first >> 16) & 0xFFFF).tolist(),
                    strict=True,
                )
            )
        for polys, reach in zip(self.polys, self.poly_reach, strict=True):
            got = self._slice(polys.s, polys.outer, reach, s_cam, polys.from_m)
            if got is None or len(got[0]) == 0:
                continue
            idx, share = got
            widen = (1.0 / np.sqrt(share)).astype(np.float32)
            # Cull by bounding sphere (widening grows it by at most (w − 1)·|delta|max) before
            # projecting every outline point: only what may show goes on.
            local = (polys.centroid[idx] - c32) @ r32.T
            radius = polys.radius[idx] + (widen - 1.0) * polys.delta_max[idx]
            near = local[:, 2] - radius <= NEAR_M
            outside = (local @ self.frustum.T + radius[:, None] < 0).any(axis=1)
            may_show = (local[:, 2] + radius > NEAR_M) & (near | ~outside)
            if not may_show.all():
                idx, share, widen = idx[may_show], share[may_show], widen[may_show]
            widen = widen[None, :, None]
            k_half = polys.pivot.shape[0] // 2
            # np.take along the point axis: about twice as fast as fancy indexing there.
            outline = np.take(polys.pivot, idx, axis=1)
            outline += np.take(polys.delta, idx, axis=1) * widen
            u, v, z = self._project(outline, r32, c32)
            vis = _visible(u, v, z, np.ones(len(idx), np.int64), cam)
            if not vis.any():
                continue
            zpos = np.maximum(np.compress(vis, z, axis=1).mean(axis=0), NEAR_M)
            band = _band(zpos, log_band)
            alone = zpos < POLY_ALONE_M
            colour = self._far_shade(polys.colour[idx][vis], band)
            key = (band << 17) | (alone.astype(np.int64) << 16) | colour
            order = np.argsort(key, kind="stable")
            key, zs = key[order], zpos[order]
            keep = np.nonzero(vis)[0][order]
            fixed = _fixed(np.take(u, keep, axis=1), np.take(v, keep, axis=1), scale)
            starts, ends = _runs(key)
            first = key[starts]
            n_groups = len(starts)
            group_band = first >> 17
            col = (first & 0xFFFF).tolist()
            kind = np.where((first >> 16) & 1, DRAW_POLYS_ALONE, DRAW_POLYS).tolist()
            group_draws = [
                (k, fixed[a:b], cl, 0)
                for a, b, cl, k in zip(starts.tolist(), ends.tolist(), col, kind, strict=True)
            ]
            if not polys.blade:
                bands.append(group_band)
                layers.append(np.ones(n_groups, np.int64))
                draws.extend(group_draws)
                continue
            # Midribs, where they show: the line through the outline's two edges' midpoints,
            # in the group's first blade's colour and width, drawn after the band's polygons.
            rib = polys.rib_colour[idx][vis][order][starts]
            rib_px = self.f_mean * MIDRIB_WIDTH_M / zs[starts].astype(np.float64)
            with_rib = (rib >= 0) & (rib_px > MIDRIB_MIN_PX)
            spine_px = (fixed[:, :k_half:2] + fixed[:, : k_half - 1 : -1][:, ::2]) // 2
            rib_thick = np.maximum(1, np.rint(rib_px)).astype(np.int64)
            # Each polygon group is followed by its midribs (in creation order), as before.
            seq_band, seq_layer = [], []
            for g, (a, b, has, rc, th) in enumerate(
                zip(
                    starts.tolist(),
                    ends.tolist(),
                    with_rib.tolist(),
                    rib.tolist(),
                    rib_thick.tolist(),
                    strict=True,
                )
            ):
                draws.append(group_draws[g])
                seq_band.append(group_band[g])
                seq_layer.append(1)
                if has:
                    draws.append((DRAW_LINE, spine_px[a:b], rc, th))
                    seq_band.append(group_band[g])
                    seq_layer.append(2)
            bands.append(np.asarray(seq_band, np.int64))
            layers.append(np.asarray(seq_layer, np.int64))
        if not draws:
            return
        # Painter's order: far bands first; in a band lines, then polygons, then midribs;
        # otherwise in the order the groups were made (lexsort is stable).
        order_all = np.lexsort((np.concatenate(layers), -np.concatenate(bands))).tolist()
        colours = self.colours
        polylines, fill_poly = cv2.polylines, cv2.fillPoly
        for i in order_all:
            kind, pts, colour, extra = draws[i]
            bgr = colours[colour]
            if kind == DRAW_LINE:
                polylines(out, pts, False, bgr, extra, cv2.LINE_8, SHIFT)
            elif kind == DRAW_POLYS:
                fill_poly(out, pts, bgr, cv2.LINE_8, SHIFT)
            else:  # near polygons one at a time: fillPoly is even-odd within a call
                for p in pts:
                    fill_poly(out, [p], bgr, cv2.LINE_8, SHIFT)

    # -- the camera -----------------------------------------------------------------------

    def _tone(self, out: Image, gain: float) -> None:
        """Vignetting, auto-exposure (metered on the vignetted frame), white balance, the clip
        and the tone curve (already in what ``out`` was drawn from): one saturating multiply."""
        toned = float(np.mean(out[::6, ::6] * self.vignette_sample))
        grey = 255.0 * (toned / 255.0) ** self.gamma  # the metered mean, before the tone curve
        ae = AUTO_EXPOSURE_GREY / max(grey, 4.0)
        g = float(np.clip(ae, 0.25, 6.0)) * self.exposure * gain
        scale = (g * self.wb_max) ** (1.0 / self.gamma) / 255.0
        cv2.multiply(out, self.vignette_wb, dst=out, scale=scale)

    def _rolling_shutter(self, out: Image, fx: FrameEffects, spec_scale: float) -> Image:
        cam = self.camera
        skew = spec_scale * READOUT_OVER_EXPOSURE * fx.blur_x_px
        wobble = spec_scale * 0.6 * fx.blur_y_px
        if skew < 0.5 and wobble < 0.5:
            return out
        phase = (fx.noise_offset[0] * 0.6180339887) % 1.0
        sign = 1.0 if fx.noise_offset[1] % 2 else -1.0
        rows = np.arange(cam.height, dtype=np.float32)
        shift = sign * skew * (rows / cam.height - 0.5) + wobble * np.sin(
            2 * np.pi * (rows / (0.4 * cam.height) + phase)
        )
        # The skew is a shear: one affine warp. A wobble is followed strip by strip, each strip
        # a shear through its first and last row's shifts (piecewise linear, ≤ 0.06 of the
        # wobble's amplitude off): cheaper than a per-pixel remap.
        strips = 1 if wobble < 0.5 else ROLLING_SHUTTER_STRIPS
        edges = np.linspace(0, cam.height, strips + 1).astype(int).tolist()
        warped = np.empty_like(out)
        for a, b in itertools.pairwise(edges):
            s0, s1 = float(shift[a]), float(shift[b - 1])
            k = (s1 - s0) / max(b - 1 - a, 1)
            # warped(x, y) = out(x + s0 + k·(y − a), y), y counted from the strip's first row
            m = np.array([[1.0, k, s0], [0.0, 1.0, float(a)]])
            cv2.warpAffine(
                out,
                m,
                (cam.width, b - a),
                dst=warped[a:b],
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_REPLICATE,
            )
        return warped

    def sun_clear_from(self, s_cam: float, e_m: float, heading: float, z_m: float) -> float:
        """Share of the direct sun reaching a camera at lateral offset ``e_m`` and height
        ``z_m`` through the rows (the rows' shadow model, raised to the camera): what a sun
        outside the frame shines through onto the lens. Kept while the lane and the camera
        move less than 1 cm."""
        key, right, spacing = self._lane(s_cam, heading)
        key = (*key, round(z_m / 0.01))
        if key not in self.sun_clear_cache:
            light = self.field.scenario.lighting
            f = self.foliage
            z = 0.01 * key[2]
            raised = replace(
                f,
                leaf_low_m=max(f.leaf_low_m - z, 0.0),
                top_m=max(f.top_m - z, 0.0),
                stalk_top_m=max(f.stalk_top_m - z, 0.0),
            )
            across = math.radians(light.sun_azimuth_deg) - heading
            rows = spacing * np.arange(-1.0, 3.0)
            n0, dn = -0.5 * spacing, 0.01
            n = n0 + dn * np.arange(round(2.0 * spacing / dn) + 1)
            share = direct_sun_share(n, rows, raised, light.sun_elevation_deg, across)
            if len(self.sun_clear_cache) >= SHADOW_CACHE_SIZE:
                self.sun_clear_cache.clear()
            self.sun_clear_cache[key] = (share, n0, dn)
        share, n0, dn = self.sun_clear_cache[key]
        i = min(max(round((e_m - right - n0) / dn), 0), len(share) - 1)
        return float(share[i])

    def _glare(
        self, out: Image, sun: SunView, visible: float, at: tuple[float, float, float, float]
    ) -> float:
        """Veiling glare, bloom, spikes and ghosts of the sun on the toned frame; returns the
        glare's strength (1: a clear sun in the frame, unoccluded; 0: none drawn).

        The strength is the light of the sun that reaches the lens (its disc's open share,
        measured in the frame; leaves over it still pass LEAF_GLOW_SHARE; outside the frame,
        the rows' transmission towards it) times how much of it the lens scatters into the
        frame, which falls off with the angle outside the field of view."""
        cam = self.camera
        reach = self.sun_power * math.exp(-sun.outside_deg / GLARE_OFF_FRAME_DEG)
        if reach < GLARE_MIN_STRENGTH:
            return 0.0
        if sun.in_frame:
            clear = visible + (1.0 - visible) * LEAF_GLOW_SHARE
        else:
            through = self.sun_clear_from(*at)
            clear = through + (1.0 - through) * LEAF_GLOW_SHARE
        strength = reach * clear
        if strength < GLARE_MIN_STRENGTH:
            return 0.0
        if self.glare_sprites is None:
            ghosts = [
                ghost_sprite(max(2, round(frac * cam.width)), self.glare_colour * tint)
                for (_, frac, _), tint in zip(GHOSTS, GHOST_TINTS_BGR, strict=True)
            ]
            self.glare_sprites = (glare_sprite(cam, self.glare_colour), ghosts)
        sprite, ghosts = self.glare_sprites
        h, w = cam.height, cam.width
        # The sprite's centre sits on the sun's pixel (clamped: beyond a frame's size outside
        # only the far halo would reach in, and the veil stands for it).
        u = min(max(sun.u_px, -w), 2.0 * w - 1)
        v = min(max(sun.v_px, -h), 2.0 * h - 1)
        x0 = min(max(round((3 * w - 1) / 2 - u), 0), 2 * w)
        y0 = min(max(round((3 * h - 1) / 2 - v), 0), 2 * h)
        cv2.addWeighted(
            out,
            1.0 - GLARE_CONTRAST * strength,
            sprite[y0 : y0 + h, x0 : x0 + w],
            strength,
            0.0,
            dst=out,
        )
        if sun.in_front and sun.outside_deg < 2.0 * GLARE_OFF_FRAME_DEG:
            # Ghosts: on the line from the sun through the image centre.
            for (pos, _, bright), ghost in zip(GHOSTS, ghosts, strict=True):
                gx = u + 2.0 * pos * (cam.cx - u)
                gy = v + 2.0 * pos * (cam.cy - v)
                _add_sprite(out, ghost, gx, gy, strength * bright * GHOST_GAIN)
        return strength

    def render(self, pose: CameraWorldPose, effects: FrameEffects | None = None) -> Image:
        from sim.render import lens_leaf_overlay

        fx = effects or FrameEffects()
        cam = self.camera
        spec = self.field.scenario.render
        r = pose.camera_from_world()
        c = np.array([pose.x_m, pose.y_m, pose.z_m])
        s_cam, e_cam, _ = self.field.centre.locate(pose.x_m, pose.y_m)
        out = np.empty((cam.height, cam.width, 3), np.uint8)
        horizon = horizon_from_gravity(r @ np.array([0.0, 0.0, -1.0]), cam)
        top = _ground_top(horizon, cam)
        if top > 0:
            out[:top] = self.top_fill[:top]
        x0, y0, heading = (float(v) for v in self.field.centre.at(s_cam))
        self._ground(r, c, (s_cam, x0, y0, heading), top, out)
        sun = sun_view(cam, r, self.sun_dir_true) if self.glare_on and self.sun_power > 0 else None
        sun_win = _sun_window(sun, cam) if sun is not None else None
        sky = self._sky(r, c, pose.yaw_rad, out, sun_win)
        self._plants(r, c, s_cam, out)
        visible = 0.0  # the share of the sun's disc that shows (open sky, no plant over it)
        if sky is not None and sky[2] is not None and sun_win is not None:
            y0_, y1_, x0_, x1_ = sun_win
            clear = sky[2] & (out[y0_:y1_, x0_:x1_] == sky[0][y0_:y1_, x0_:x1_]).all(axis=2)
            visible = float(clear.mean())
        # The sky pixels no plant covers get no surface detail: find them before it goes on.
        open_sky = None
        if sky is not None:
            rows = sky[0].shape[0]
            same = cv2.cvtColor(cv2.absdiff(out[:rows], sky[0]), cv2.COLOR_BGR2GRAY) == 0
            open_sky = (same & (sky[1] > 0)).view(np.uint8)
        # Surface detail and vignetting multiply the scene's light, before the camera's curve.
        w, h = DETAIL_TILE_PX
        ox = (fx.noise_offset[0] * 7) % (w - cam.width + 1) if cam.width <= w else 0
        oy = (fx.noise_offset[1] * 5) % (h - cam.height + 1) if cam.height <= h else 0
        if cam.width <= w and cam.height <= h:
            cv2.multiply(
                out, self.detail[oy : oy + cam.height, ox : ox + cam.width], dst=out, scale=1 / 128
            )
        if sky is not None and open_sky is not None:
            cv2.copyTo(sky[0], open_sky, out[: sky[0].shape[0]])
        self._tone(out, fx.gain)
        if sun is not None:
            self.last_glare = self._glare(out, sun, visible, (s_cam, e_cam, heading, pose.z_m))
        # The lens and the demosaicing soften every edge a little (the drawing is aliased).
        cv2.GaussianBlur(out, (3, 3), self.optics_sigma_px, dst=out)
        kx, ky = round(fx.blur_x_px), round(fx.blur_y_px)
        if kx >= 2 or ky >= 2:
            cv2.blur(out, (max(kx, 1), max(ky, 1)), dst=out)
        out = self._rolling_shutter(out, fx, spec.rolling_shutter)
        if fx.lens_leaf is not None:
            lens_leaf_overlay(cam, fx.lens_leaf, out)
        nx = fx.noise_offset[0] % (self.noise_bank[0] - cam.width + 1)
        ny = fx.noise_offset[1] % (self.noise_bank[1] - cam.height + 1)
        if self.field.scenario.camera.noise_std > 0:
            cv2.add(out, self.noise_add[ny : ny + cam.height, nx : nx + cam.width], dst=out)
            cv2.subtract(out, self.noise_sub[ny : ny + cam.height, nx : nx + cam.width], dst=out)
        if self.jpeg_quality:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if ok:
                out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out


SPINE_MID = 2  # the middle of a 5-point classic spine
DRAW_LINE, DRAW_POLYS, DRAW_POLYS_ALONE = 0, 1, 2  # kinds of draw call


def _band(depth_m: NDArray[np.float32], log_band: float) -> NDArray[np.int64]:
    """Depth band, far bands twice as deep as near ones: fewer draw calls where things are small."""
    band = np.floor(np.log(depth_m / NEAR_M) / log_band).astype(np.int64)
    return np.where(band > FAR_BAND, FAR_BAND + (band - FAR_BAND) // 2, band)


def _fixed(u: NDArray[np.float32], v: NDArray[np.float32], scale: float) -> NDArray[np.int32]:
    """Point-major (K, N) image points → cv2's fixed point (SHIFT fractional bits), (N, K, 2)."""
    fixed = np.empty((u.shape[1], u.shape[0], 2), np.int32)
    fixed[:, :, 0] = np.rint(u * scale).T
    fixed[:, :, 1] = np.rint(v * scale).T
    return fixed


def _runs(key: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Starts and ends of the runs of equal values in a sorted key."""
    cuts = np.nonzero(key[1:] != key[:-1])[0] + 1
    return np.concatenate([[0], cuts]), np.concatenate([cuts, [len(key)]])


def _frustum_planes(cam: Camera, margin_px: float = 1.0) -> NDArray[np.float32]:
    """Unit normals (4, 3) of the planes through the camera centre bounding the frame, grown
    by ``margin_px``, pointing in: n·P < 0 for a camera point P that projects outside."""
    w, h = cam.width + margin_px, cam.height + margin_px
    planes = np.array(
        [
            [cam.fx, 0.0, cam.cx + margin_px],  # u > −margin
            [-cam.fx, 0.0, w - cam.cx],  # u < width + margin
            [0.0, cam.fy, cam.cy + margin_px],
            [0.0, -cam.fy, h - cam.cy],
        ]
    )
    return (planes / np.linalg.norm(planes, axis=1, keepdims=True)).astype(np.float32)


def _visible(u, v, z, thick, cam: Camera) -> NDArray[np.bool_]:
    """Of point-major (K, N) points: the shapes whose box overlaps the frame (± thickness)."""
    return (
        (z.max(axis=0) > NEAR_M)
        & (u.max(axis=0) > -thick)
        & (u.min(axis=0) < cam.width + thick)
        & (v.max(axis=0) > -thick)
        & (v.min(axis=0) < cam.height + thick)
    )


def _ground_top(horizon: NDArray[np.float64], cam: Camera) -> int:
    a, b, c = horizon
    if abs(b) < 1e-9:
        return 0
    y = min(-(a * x + c) / b for x in (-0.5, cam.width - 0.5))
    return min(max(math.floor(y) - 1, 0), cam.height)


def _sorted_lines(pts, width, colour, s, rank, outer, reach) -> _Lines:
    o = np.argsort(s, kind="stable")
    return _Lines(
        np.ascontiguousarray(pts[o].astype(np.float32).transpose(1, 0, 2)),
        np.asarray(width, np.float32)[o],
        colour[o],
        s[o],
        rank[o],
        outer[o],
        reach[o],
    )


def _sorted_polys(
    outline, centre, colour, rib, s, rank, outer, blade, from_m=0.0, until_m=math.inf
) -> _Polys:
    o = np.argsort(s, kind="stable")
    centre = centre[o].astype(np.float32)
    # Blades widen about the matching spine point, leaflets about their centre.
    pivot = np.concatenate([centre, centre[:, ::-1]], axis=1) if blade else centre
    points = outline[o].astype(np.float32)
    delta = points - pivot
    centroid = points.mean(axis=1)
    # A little slack over the exact radius: float32 rounding must not cull a visible edge.
    radius = np.linalg.norm(points - centroid[:, None], axis=2).max(axis=1) * 1.01 + 1e-4
    return _Polys(
        np.ascontiguousarray(pivot.transpose(1, 0, 2)),
        np.ascontiguousarray(delta.transpose(1, 0, 2)),
        centroid,
        radius.astype(np.float32),
        (np.linalg.norm(delta, axis=2).max(axis=1) * 1.01).astype(np.float32),
        colour[o],
        rib[o],
        s[o],
        rank[o],
        outer[o],
        blade,
        from_m,
        until_m,
    )


@dataclass(frozen=True)
class RowFoliage:
    """What a row puts between the ground and a low sun, measured from the field's plants:
    leaves from ``leaf_low_m`` to ``top_m`` in bands by distance from the row (band k spans
    ``leaf_edges_m[k]``…``leaf_edges_m[k + 1]`` on either side) with leaf area density
    ``leaf_density[k]`` (m² of leaf per m³: dense at the row, sparse at the leaf tips over the
    lane), and a thin slab of stalks ``SHADOW_STALK_SLAB_M`` wide up to ``stalk_top_m`` with
    ``stalk_density`` (m² of stalk side per m³)."""

    leaf_edges_m: tuple[float, ...]
    leaf_low_m: float
    top_m: float
    leaf_density: tuple[float, ...]
    stalk_top_m: float
    stalk_density: float

    def slabs(self) -> list[tuple[float, float, float, float, float]]:
        """(offset from the row, width, bottom, top, optical depth per metre of ray) of the
        row's slabs; leaves' projection is SHADOW_LEAF_G x SHADOW_CLUMPING, stalks' 1."""
        out = [(0.0, SHADOW_STALK_SLAB_M, 0.0, self.stalk_top_m, self.stalk_density)]
        edges = self.leaf_edges_m
        for k, rho in enumerate(self.leaf_density):
            a, b = edges[k], edges[k + 1]
            kk = rho * SHADOW_LEAF_G * SHADOW_CLUMPING
            for side in (-1.0, 1.0):
                out.append((side * 0.5 * (a + b), b - a, self.leaf_low_m, self.top_m, kk))
        return [x for x in out if x[4] > 0.0 and x[3] > x[2]]


SHADOW_LEAF_BANDS = 4  # bands of leaf density by distance from the row


def row_foliage(field: Field) -> RowFoliage:
    """Measure the rows' foliage from the primitives (leaf and stalk polylines of the rows)."""
    prim = field.primitives
    in_row = prim.row >= 0
    leaf = in_row & np.isin(prim.colour, (*CORN_LEAF, *SOY_LEAF))
    stalk = in_row & np.isin(prim.colour, CORN_STALK)
    rows = np.unique(prim.row[in_row])
    length_m = max(float(prim.s[-1] - prim.s[0]), 1.0) if len(prim.s) else 1.0
    row_m = length_m * max(len(rows), 1)

    def lateral(sel: NDArray[np.bool_]) -> NDArray[np.float64]:
        # Each segment midpoint's offset from its own row, across the row (row frame at s).
        pts = prim.points[sel].astype(np.float64)
        mid = 0.5 * (pts[:, 1:] + pts[:, :-1])
        x, y, h = field.centre.at(prim.s[sel])
        e = -(mid[:, :, 0] - x[:, None]) * np.sin(h)[:, None]
        e += (mid[:, :, 1] - y[:, None]) * np.cos(h)[:, None]
        amp, k, phase = field.row_wander[prim.row[sel]].T
        row = field.row_offsets_m[prim.row[sel]] + amp * np.sin(k * prim.s[sel] + phase)
        return e - row[:, None]

    def seg_area_m2(sel: NDArray[np.bool_]) -> NDArray[np.float64]:
        pts = prim.points[sel].astype(np.float64)
        seg = np.linalg.norm(np.diff(pts, axis=2 - 1), axis=2)
        return seg * prim.width_m[sel][:, None]

    height = field.scenario.crop.plant_height_m
    if leaf.any():
        z = prim.points[leaf][:, :, 2]
        low, top = (float(v) for v in np.percentile(z, [10.0, 98.0]))
        top = max(top, low + 0.05)
        off = np.abs(lateral(leaf)).ravel()
        # Blades are drawn with a tapering profile (mean ≈ 0.7 of their width).
        area = 0.7 * seg_area_m2(leaf).ravel()
        reach = max(float(np.percentile(off, 95.0)), 0.02)
        edges = np.linspace(0.0, reach, SHADOW_LEAF_BANDS + 1)
        per_band, _ = np.histogram(np.minimum(off, reach), edges, weights=area)
        density = per_band / row_m / (2.0 * np.diff(edges) * (top - low))
        edges_t = tuple(float(v) for v in edges)
        density_t = tuple(float(v) for v in density)
    else:
        low, top, edges_t, density_t = 0.0, height, (0.0, 0.02), (0.0,)
    if stalk.any():
        stalk_top = float(np.percentile(prim.points[stalk][:, :, 2], 98.0))
        stalk_area = float(seg_area_m2(stalk).sum())
        stalk_density = stalk_area / row_m / (SHADOW_STALK_SLAB_M * max(stalk_top, 0.05))
    else:
        stalk_top, stalk_density = 0.0, 0.0
    return RowFoliage(edges_t, low, top, density_t, stalk_top, stalk_density)


def direct_sun_share(
    n_m: NDArray[np.float64],
    rows_m: NDArray[np.float64],
    foliage: RowFoliage,
    sun_elevation_deg: float,
    sun_across_rad: float,
    repeat_rows: bool = True,
) -> NDArray[np.float64]:
    """Share of the direct sun reaching the ground at lateral offsets ``n_m`` (left +) through
    rows at ``rows_m``: exp(−optical depth) along the ray towards the sun, which rises at the
    sun's elevation and crosses the rows at ``sun_across_rad`` (the sun's azimuth relative to
    the row direction: 0 down the row, π/2 square across it from the left). The ray's
    horizontal distance t meets a row's slab where its lateral position n + t·sin(β) is
    within the slab and its height t·tan(el) within the slab's heights; each metre of ray
    there adds density x projection (G x clumping for leaves, 1 for stalks seen from the
    side) of optical depth. Far from the camera the rows go on at the field's spacing
    (``repeat_rows``; without it the rows given stand alone)."""
    tan_el = math.tan(math.radians(max(sun_elevation_deg, 0.5)))
    sec_el = math.sqrt(1.0 + tan_el * tan_el)
    sin_b = math.sin(sun_across_rad)
    # Rows repeated at the spacing, towards the sun, as far as the tallest shadow reaches.
    gaps = np.sort(np.diff(np.sort(rows_m)))
    spacing = float(gaps[len(gaps) // 2]) if len(gaps) else 1.0  # the median gap, cheaply
    reach = foliage.top_m / tan_el * abs(sin_b) + spacing + foliage.leaf_edges_m[-1]
    lo, hi = float(rows_m.min()), float(rows_m.max())
    extra_n = min(SHADOW_MAX_ROWS, math.ceil(reach / max(spacing, 0.1))) if repeat_rows else 0
    more = spacing * np.arange(1, extra_n + 1)
    # Only the rows on the sun's side can stand between the ground here and the sun.
    beyond = hi + more if sin_b > 0 else lo - more if sin_b < 0 else more[:0]
    rows = np.concatenate([np.sort(rows_m), beyond])
    slabs = np.asarray(foliage.slabs(), np.float64).reshape(-1, 5)
    if len(slabs) == 0:
        return np.ones(len(n_m))
    offset, width, z_lo, z_hi, k = slabs.T  # (S,) each; axes below: (point, row, slab)
    n = n_m[:, None, None]
    centre = rows[None, :, None] + offset[None, None, :]
    t_lo, t_hi = z_lo / tan_el, z_hi / tan_el  # where the ray is within the slab's heights
    if abs(sin_b) > 1e-6:
        a = (centre - 0.5 * width - n) / sin_b
        b = (centre + 0.5 * width - n) / sin_b
        enter, leave = np.minimum(a, b), np.maximum(a, b)
    else:  # down the row: inside a slab all the way, or never
        inside = np.abs(centre - n) < 0.5 * width
        enter = np.where(inside, -np.inf, np.inf)
        leave = np.where(inside, np.inf, -np.inf)
    path = np.minimum(leave, t_hi) - np.maximum(np.maximum(enter, t_lo), 0.0)
    depth = sec_el * (np.clip(path, 0.0, None) * k).sum(axis=(1, 2))
    return np.exp(-depth)


@dataclass(frozen=True)
class SunView:
    """Where the sun is for one camera pose: its pixel (u, v) (possibly outside the frame),
    whether it is in front of the camera and in the frame, and how far (°) outside the frame
    it is (0 inside)."""

    u_px: float
    v_px: float
    in_front: bool
    in_frame: bool
    outside_deg: float


def sun_view(cam: Camera, r: NDArray[np.float64], sun_dir: NDArray[np.float64]) -> SunView:
    """The sun's pixel through the pinhole model of ``cropfollow.camera`` (camera frame: X
    right, Y down, Z forward; u = fx X/Z + cx), and its angle to the nearest frame pixel."""
    x, y, z = (float(v) for v in r @ sun_dir)
    w, h = cam.width, cam.height
    if z > 1e-9:
        u, v = cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy
        uc, vc = min(max(u, -0.5), w - 0.5), min(max(v, -0.5), h - 0.5)
    else:
        # Behind the camera: the nearest frame pixel lies on the border, towards (X, Y).
        du, dv = cam.fx * x, cam.fy * y
        if math.hypot(du, dv) < 1e-12:
            du = 1.0
        t = min(_to_border(du, cam.cx, w), _to_border(dv, cam.cy, h))
        uc, vc = cam.cx + t * du, cam.cy + t * dv
        u, v = cam.cx + 1e6 * du, cam.cy + 1e6 * dv  # "at infinity" in that direction
    inside = z > 1e-9 and -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5
    ray = np.array([(uc - cam.cx) / cam.fx, (vc - cam.cy) / cam.fy, 1.0])
    cos = float(np.dot(ray / np.linalg.norm(ray), [x, y, z]))
    outside = 0.0 if inside else math.degrees(math.acos(min(max(cos, -1.0), 1.0)))
    return SunView(u, v, z > 1e-9, inside, outside)


def _sun_window(sun: SunView, cam: Camera) -> tuple[int, int, int, int] | None:
    """Rows y0:y1 and columns x0:x1 of the SUN_DISC_PX window around the sun's pixel, when
    the sun is in the frame."""
    if not sun.in_frame:
        return None
    u, v = round(sun.u_px), round(sun.v_px)
    x0, x1 = max(u - SUN_DISC_PX, 0), min(u + SUN_DISC_PX + 1, cam.width)
    y0, y1 = max(v - SUN_DISC_PX, 0), min(v + SUN_DISC_PX + 1, cam.height)
    return (y0, y1, x0, x1) if x1 > x0 and y1 > y0 else None


def _add_sprite(out: Image, sprite: Image, cx: float, cy: float, weight: float) -> None:
    """Add ``weight`` x ``sprite`` centred at (cx, cy), clipped to the frame."""
    sh, sw = sprite.shape[:2]
    x0, y0 = round(cx - (sw - 1) / 2), round(cy - (sh - 1) / 2)
    a0, b0 = max(x0, 0), max(y0, 0)
    a1, b1 = min(x0 + sw, out.shape[1]), min(y0 + sh, out.shape[0])
    if a1 <= a0 or b1 <= b0:
        return
    roi = out[b0:b1, a0:a1]
    cv2.addWeighted(roi, 1.0, sprite[b0 - y0 : b1 - y0, a0 - x0 : a1 - x0], weight, 0.0, dst=roi)


def _to_border(step: float, centre: float, size: int) -> float:
    """How many ``step``s from ``centre`` reach the frame's edge (pixel centres −0.5 … size−0.5)."""
    if step > 0:
        return (size - 0.5 - centre) / step
    if step < 0:
        return (-0.5 - centre) / step
    return math.inf


def glare_bgr(sun_elevation_deg: float) -> NDArray[np.float64]:
    """The glare's colour (BGR, brightest channel 1): a low sun is yellow-orange, since the
    long path through the air scatters its blue away; higher up it is white."""
    warm = min(max(1.0 - sun_elevation_deg / GLARE_WARM_BELOW_DEG, 0.0), 1.0)
    return np.array([1.0 - 0.45 * warm, 1.0 - 0.18 * warm, 1.0])


def glare_sprite(cam: Camera, colour_bgr: NDArray[np.float64]) -> Image:
    """The sun's veil, bloom, halo and diffraction spikes around the centre of a (3H, 3W) image, in
    grey levels of the frame (255: the clip), by the angle to the sun (the pixels' angular
    size from fx and fy): the clipped disc, a bloom and a halo falling exponentially with
    angle, GLARE_RAY_COUNT spikes, on a uniform veil of GLARE_VEIL_DN."""
    h, w = 3 * cam.height, 3 * cam.width
    # Computed at half resolution and scaled up (it is smooth but for the disc and spikes,
    # which the optics soften anyway): a quarter of the time.
    yy, xx = np.mgrid[0:h:2, 0:w:2].astype(np.float32) + 0.5
    ax = (xx - (w - 1) / 2) / cam.fx
    ay = (yy - (h - 1) / 2) / cam.fy
    theta = np.degrees(np.hypot(ax, ay))  # small angles; the halo far out is faint anyway
    phi = np.arctan2(ay, ax)
    level = 255.0 * np.exp(-theta / GLARE_BLOOM_DEG) + 120.0 * np.exp(-theta / GLARE_HALO_DEG)
    spikes = np.abs(np.cos(0.5 * GLARE_RAY_COUNT * phi)) ** 60
    level += 110.0 * spikes * np.exp(-theta / (2.5 * GLARE_BLOOM_DEG))
    level = np.where(theta < 1.0, 255.0, level) + GLARE_VEIL_DN  # the veil: everywhere
    img = np.clip(level[:, :, None] * colour_bgr[None, None, :].astype(np.float32), 0, 255)
    return cv2.resize(img.astype(np.uint8), (w, h), interpolation=cv2.INTER_LINEAR)


def ghost_sprite(radius_px: int, colour_bgr: NDArray[np.float64]) -> Image:
    """One lens ghost: a soft-edged disc (the aperture's image after two reflections)."""
    size = 2 * radius_px + 3
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) - (size - 1) / 2
    r = np.hypot(xx, yy) / max(radius_px, 1)
    level = 255.0 * np.clip(1.2 - r, 0.0, 1.0) ** 0.7 * (0.6 + 0.4 * r.clip(0, 1))
    return np.clip(level[:, :, None] * colour_bgr[None, None, :], 0, 255).astype(np.uint8)


def laplacian_std(frame: Image) -> float:
    """Texture: the std of the Laplacian of the grey frame (high for hard edges and detail)."""
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).std())


__all__ = ["FieldRenderer", "LensLeaf", "laplacian_std"]
