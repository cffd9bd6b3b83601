"""Procedural textures of the field look: soil, the sky panorama with its skyline, the canopy
ceiling and the multiplicative surface-detail tile.

Everything here is made once per field (``sim.render_field.FieldRenderer``) from its own
random generator, so the classic look's random draws, and with them its frames, are untouched.
Colours are BGR; values are scene radiance in 8-bit units before the camera's exposure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sim.scenario import Scenario

Image = NDArray[np.uint8]

PANORAMA_DEG_PER_PX = 0.35  # azimuth and elevation resolution of the sky panorama
PANORAMA_W_PX = round(360.0 / PANORAMA_DEG_PER_PX)
PANORAMA_EL_RANGE_DEG = (-6.0, 84.0)  # rows of the panorama: elevation bottom → top
CANOPY_TILE_PX = 256
CANOPY_TILE_RES_M = 0.02  # a 5.1 m periodic ceiling tile
DETAIL_TILE_PX = (512, 384)  # larger than a frame so per-frame offsets vary it


def fractal_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    scale_px: float,
    stretch: float = 1.0,
    angle_rad: float = 0.0,
) -> NDArray[np.float32]:
    """Zero-mean, unit-std periodic noise smoothed over ``scale_px`` (stretched along an angle)."""
    h, w = shape
    white = rng.standard_normal((h, w))
    ky, kx = np.meshgrid(np.fft.fftfreq(h), np.fft.fftfreq(w), indexing="ij")
    along = kx * math.cos(angle_rad) + ky * math.sin(angle_rad)
    across = -kx * math.sin(angle_rad) + ky * math.cos(angle_rad)
    filt = np.exp(-0.5 * ((along * stretch) ** 2 + across**2) * (2 * np.pi * scale_px) ** 2)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def _wrap_offsets(size: int) -> list[tuple[int, int]]:
    """Offsets of the nine periodic copies a stroke is drawn in, so that a tile wraps."""
    return [(ox, oy) for ox in (-size, 0, size) for oy in (-size, 0, size)]


def soil_lit_share(scenario: Scenario) -> float:
    """The share of the soil tile in sunflecks (the canopy's dappled shadow): under a closed
    canopy few, under early plants most. The field look's row shadows are relative to it."""
    closed = scenario.canopy_closed
    early = scenario.crop.growth_stage == "early" and not closed
    return 0.12 if closed else (0.85 if early else 0.45)


def soil_tile(
    scenario: Scenario, rng: np.random.Generator, size: int, res_m: float, shade: float, sun: float
) -> Image:
    """Periodic soil: clods with lit tops and shadowed undersides, cracks, residue, stones,
    and the canopy's hard shadow with sunflecks ``sun`` times brighter than the ``shade``."""
    g, light = scenario.ground, scenario.lighting
    dry = np.array([120, 142, 168], np.float32)
    wet = np.array([46, 60, 82], np.float32)
    soil = dry + (wet - dry) * g.soil_moisture
    n = (
        0.5 * fractal_noise(rng, (size, size), 20)
        + 0.35 * fractal_noise(rng, (size, size), 3)
        + 0.3 * fractal_noise(rng, (size, size), 0.8)
    )
    img = soil[None, None, :] * (1.0 + 0.2 * n[:, :, None])
    # Clods: bumps lit from the sun's side. A bump field's gradient along the sun's azimuth
    # shades it like relief.
    bumps = np.maximum(fractal_noise(rng, (size, size), 2.2), 0.0) ** 1.5
    az = math.radians(light.sun_azimuth_deg)
    gy, gx = np.gradient(bumps)
    relief = (gx * math.cos(az) + gy * math.sin(az)) * 2.5
    img *= np.clip(1.0 + relief, 0.45, 1.7)[:, :, None]
    tile = np.clip(img, 0, 255).astype(np.uint8)
    # Cracks: dark random walks, drawn in every periodic copy so the tile wraps.
    crack = tuple(float(c) for c in soil * 0.45)
    for _ in range(int(40 * (1.0 - g.soil_moisture) + 8)):
        p = rng.uniform(0, size, 2)
        heading = rng.uniform(0, 2 * np.pi)
        pts = [p.copy()]
        for _ in range(int(rng.integers(4, 12))):
            heading += rng.normal(0, 0.6)
            p = p + rng.uniform(3, 9) * np.array([math.cos(heading), math.sin(heading)])
            pts.append(p.copy())
        poly = np.rint(np.asarray(pts)).astype(np.int32)
        for ox, oy in _wrap_offsets(size):
            cv2.polylines(tile, [poly + np.array([ox, oy], np.int32)], False, crack, 1)
    # Residue: straw fragments with a lit edge (their own stream, so that the draws after
    # them do not depend on how many there are), and small pale stones.
    draw_residue(
        tile,
        residue_strokes(np.random.default_rng(int(rng.integers(2**63))), g.residue_cover, size),
    )
    stones = rng.random((size, size)) < 0.003
    tile[stones] = np.clip(tile[stones].astype(np.float32) * 1.6, 0, 255).astype(np.uint8)
    # Light: shade everywhere, hard-edged sunflecks where the canopy lets the sun through,
    # elongated along the sun's azimuth when it is low.
    stretch = float(np.clip(1.0 / math.tan(math.radians(max(light.sun_elevation_deg, 5.0))), 1, 4))
    mask = fractal_noise(rng, (size, size), 9, stretch, az) + 0.6 * fractal_noise(
        rng, (size, size), 2.5, stretch, az
    )
    lit_share = soil_lit_share(scenario)
    threshold = float(np.quantile(mask, 1.0 - lit_share))
    lit = cv2.GaussianBlur((mask > threshold).astype(np.float32), (0, 0), 0.7)
    gain = shade * (1.0 + (sun - 1.0) * lit)
    return np.clip(tile.astype(np.float32) * gain[:, :, None], 0, 255).astype(np.uint8)


RESIDUE_LENGTH_PX = (6.0, 50.0)  # straw fragment length, uniform: 5–40 cm at 8 mm texels
RESIDUE_THICK_PX = (1, 2, 3)  # the lit stroke's width; the shaded edge under it is one wider
RESIDUE_COVER_MAX = 0.95  # a cover of 1 would need infinitely many random strokes
STRAW_BGR = ((135, 175, 200), (155, 190, 210), (100, 130, 155))


@dataclass(frozen=True)
class ResidueStrokes:
    """Straw fragments on a periodic tile: start points (N, 2) and ends (N, 2) in texels,
    the lit stroke's width (N,), and each fragment's base colour (N, 3), BGR."""

    start: NDArray[np.float64]
    end: NDArray[np.float64]
    thick: NDArray[np.int64]
    colour: NDArray[np.float64]
    size: int


# What cv2.line covers with a stroke of thickness w (the shaded stroke, lit width + 1):
# texels per texel of length and at the two ends together, a least-squares fit over 400
# random strokes of 6–50 texels each (OpenCV's thick lines are not exactly w wide).
RESIDUE_FOOTPRINT_PX = {2: (2.89, 7.5), 3: (4.79, 16.7), 4: (4.87, 14.7)}


def residue_stroke_area_px() -> float:
    """Expected footprint (texels²) of one fragment: its shaded stroke, length L and
    thickness w = lit + 1 drawn independently (RESIDUE_FOOTPRINT_PX)."""
    mean_l = 0.5 * sum(RESIDUE_LENGTH_PX)
    per = [RESIDUE_FOOTPRINT_PX[w + 1] for w in RESIDUE_THICK_PX]
    return float(np.mean([k * mean_l + ends for k, ends in per]))


def residue_count(cover: float, size: int) -> int:
    """Fragments whose union covers the share ``cover`` of a size² tile: N random strokes of
    area a cover 1 − exp(−N·a/A) of an area A (a Boolean model: each texel is missed by
    every stroke independently), so N = −ln(1 − c)·A/a, with c capped at RESIDUE_COVER_MAX."""
    if not 0.0 <= cover <= 1.0:
        raise ValueError(f"residue cover must be in [0, 1] (a share of the soil), got {cover}")
    c = min(cover, RESIDUE_COVER_MAX)
    return round(-math.log1p(-c) * size * size / residue_stroke_area_px())


def residue_strokes(rng: np.random.Generator, cover: float, size: int) -> ResidueStrokes:
    """Random straw fragments that cover the share ``cover`` of a periodic size² tile."""
    n = residue_count(cover, size)
    length = rng.uniform(*RESIDUE_LENGTH_PX, n)
    angle = rng.uniform(0.0, np.pi, n)
    start = rng.uniform(0.0, size, (n, 2))
    end = start + length[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    straw = np.asarray(STRAW_BGR, np.float64)
    colour = straw[rng.integers(0, len(straw), n)] * rng.uniform(0.8, 1.15, n)[:, None]
    thick = np.asarray(RESIDUE_THICK_PX)[rng.integers(0, len(RESIDUE_THICK_PX), n)]
    return ResidueStrokes(start, end, thick, colour, size)


def _stroke_copies(strokes: ResidueStrokes):
    """(i, p0, p1) for every stroke and every periodic copy of it that reaches the tile."""
    size = strokes.size
    lo = np.minimum(strokes.start, strokes.end) - 4.0
    hi = np.maximum(strokes.start, strokes.end) + 4.0
    for ox, oy in _wrap_offsets(size):
        reach = (lo[:, 0] + ox < size) & (hi[:, 0] + ox > 0) & (lo[:, 1] + oy < size)
        reach &= hi[:, 1] + oy > 0
        off = np.array([ox, oy])
        p0 = (strokes.start + off).astype(int).tolist()
        p1 = (strokes.end + off).astype(int).tolist()
        for i in np.nonzero(reach)[0].tolist():
            yield i, tuple(p0[i]), tuple(p1[i])


def draw_residue(tile: Image, strokes: ResidueStrokes) -> None:
    """Each fragment: a shaded stroke one texel wider under a lit one (a lit and a shaded edge)."""
    thick = strokes.thick.tolist()
    dark = (strokes.colour * 0.6).tolist()
    lit = np.minimum(strokes.colour * 1.1, 255).tolist()
    for i, p0, p1 in _stroke_copies(strokes):
        cv2.line(tile, p0, p1, dark[i], thick[i] + 1)
        cv2.line(tile, p0, p1, lit[i], thick[i])


def residue_mask(strokes: ResidueStrokes) -> NDArray[np.bool_]:
    """Where the fragments lie on the tile: the same strokes ``draw_residue`` draws."""
    mask = np.zeros((strokes.size, strokes.size), np.uint8)
    thick = strokes.thick.tolist()
    for i, p0, p1 in _stroke_copies(strokes):
        cv2.line(mask, p0, p1, 255, thick[i] + 1)
    return mask > 0


def _skyline_profile(
    rng: np.random.Generator, amount: float, width: int
) -> tuple[NDArray[np.float32], NDArray[np.int8]]:
    """Top elevation (°) of what stands on the horizon at each panorama column, and its kind
    (0 nothing, 1 trees, 2 building)."""
    top = np.zeros(width, np.float32)
    kind = np.zeros(width, np.int8)
    if amount <= 0:
        return top, kind
    # Tree lines: shelterbelts and woodlots a few hundred metres off, with bumpy crowns.
    crowns = fractal_noise(rng, (1, width), 3.0)[0] * 0.35 + fractal_noise(rng, (1, width), 12)[0]
    for _ in range(int(rng.poisson(5 * amount)) + 1):
        centre = rng.uniform(0, width)
        half = rng.uniform(0.03, 0.14) * width
        height = rng.uniform(1.0, 3.5)
        cols = (np.arange(int(centre - half), int(centre + half)) % width).astype(int)
        h = height * (1.0 + 0.25 * crowns[cols]) + 0.4 * np.abs(crowns[(cols * 7) % width])
        top[cols] = np.maximum(top[cols], h)
        kind[cols] = 1
    # Buildings: barns, sheds and silos, flat or pitched tops.
    for _ in range(int(rng.poisson(3 * amount))):
        c0 = int(rng.uniform(0, width))
        w = int(rng.uniform(4, 30))
        h = rng.uniform(0.6, 2.6)
        cols = np.arange(c0, c0 + w) % width
        roof = h + rng.uniform(0, 0.8) * (1 - np.abs(np.linspace(-1, 1, w)))
        if rng.random() < 0.3:  # a silo: tall and narrow
            cols = cols[: max(3, w // 4)]
            roof = np.full(len(cols), h * 2.2)
        top[cols] = np.maximum(top[cols], roof[: len(cols)])
        kind[cols] = 2
    return top, kind


def sky_panorama(scenario: Scenario, rng: np.random.Generator, sun: float) -> Image:
    """Equirectangular sky by azimuth (columns, world-fixed) and elevation (rows, top = high):
    gradient, sun and glare, clouds, and the skyline. Lookups wrap around 360° (BORDER_WRAP)."""
    light = scenario.lighting
    el_lo, el_hi = PANORAMA_EL_RANGE_DEG
    rows = round((el_hi - el_lo) / PANORAMA_DEG_PER_PX)
    el = el_hi - (np.arange(rows) + 0.5) * PANORAMA_DEG_PER_PX  # top row highest
    az = (np.arange(PANORAMA_W_PX) + 0.5) * PANORAMA_DEG_PER_PX - 180.0
    t = np.clip(el / 50.0, 0.0, 1.0)[:, None, None]
    zenith = np.array([200, 130, 70], np.float32)
    horizon = np.array([240, 222, 205], np.float32)
    grey = np.array([215, 212, 208], np.float32)
    clear = horizon * (1 - t**0.6) + zenith * t**0.6
    sky = clear * (1 - light.overcast) + grey * light.overcast * (1.0 - 0.2 * t)
    sky = np.broadcast_to(sky, (rows, PANORAMA_W_PX, 3)).copy()
    # Clouds: bright puffs, more of them the more overcast.
    cloud = fractal_noise(rng, (rows, PANORAMA_W_PX), 22, 3.0) + 0.25 * fractal_noise(
        rng, (rows, PANORAMA_W_PX), 6, 2.0
    )
    cover = np.clip((cloud - (1.4 - 1.8 * light.overcast)) * 0.7, 0, 1)[:, :, None]
    sky = sky * (1 - cover) + np.array([245, 245, 245], np.float32) * cover
    # The sun and its glare: world-fixed at the lighting's azimuth and elevation.
    saz, sel = light.sun_azimuth_deg, light.sun_elevation_deg
    daz = (az[None, :] - saz + 180.0) % 360.0 - 180.0
    dist = np.hypot(daz * np.cos(np.radians(0.5 * (el[:, None] + sel))), el[:, None] - sel)
    glare = sun * (np.exp(-dist / 9.0) * 0.6 + (dist < 1.6) * 4.0)
    sky = sky * (1 + glare[:, :, None])
    # Skyline: trees dark green, buildings grey or red, hazy with distance.
    top, kind = _skyline_profile(rng, scenario.render.skyline, PANORAMA_W_PX)
    tree = np.array([55, 80, 60], np.float32)
    haze = horizon * 0.85
    below = el[:, None] < top[None, :]
    trees = below & (kind[None, :] == 1)
    texture = 1.0 + 0.25 * fractal_noise(rng, (rows, PANORAMA_W_PX), 0.8)
    sky[trees] = (tree * 0.75 + haze * 0.25) * texture[trees][:, None]
    houses = below & (kind[None, :] == 2)
    wall = np.where(
        (np.arange(PANORAMA_W_PX) // 17 % 3 == 0)[None, :, None],
        np.array([60, 60, 150], np.float32),
        np.array([185, 185, 180], np.float32),
    )
    sky[houses] = np.broadcast_to(wall, sky.shape)[houses] * 0.8 + haze * 0.2
    # Below the horizon: far fields, a hazy green-brown band.
    far = el[:, None] < 0.0
    far_field = np.array([80, 120, 115], np.float32) * (1.0 + 0.1 * texture[:, :, None])
    sky = np.where(far[:, :, None], far_field, sky)
    pano = np.clip(sky, 0, 255).astype(np.uint8)
    return pano


def canopy_tile(rng: np.random.Generator, shade: float, sun: float) -> Image:
    """The closed canopy overhead as a periodic BGR tile: leaves, some of them sunlit and
    translucent, and gaps to the sky (pure black, which no leaf colour is)."""
    size = CANOPY_TILE_PX
    greens = np.array([[25, 90, 45], [30, 115, 60], [45, 140, 80], [60, 170, 120]], np.float32)
    # Dark leaves behind, and gaps to the sky as a few soft-edged blobs (~12% of the area).
    back = 0.6 * fractal_noise(rng, (size, size), 2.0)
    img = np.clip(greens[0] * shade * (0.8 + 0.2 * back[:, :, None]), 1, 255).astype(np.uint8)
    gaps = fractal_noise(rng, (size, size), 7.0)
    img[gaps > np.quantile(gaps, 0.88)] = 0
    for _ in range(500):
        p = rng.uniform(0, size, 2)
        angle = rng.uniform(0, np.pi)
        length = rng.uniform(10, 45)
        width = int(rng.integers(2, 6))
        d = np.array([math.cos(angle), math.sin(angle)]) * length
        level = rng.integers(0, 4)
        lit = sun if level == 3 and rng.random() < 0.5 else 1.0
        colour = np.clip(greens[level] * shade * lit, 1, 255)
        bgr = tuple(float(c) for c in colour)
        for ox, oy in _wrap_offsets(size):
            p0 = (int(p[0] + ox), int(p[1] + oy))
            p1 = (int(p[0] + d[0] + ox), int(p[1] + d[1] + oy))
            cv2.line(img, p0, p1, bgr, width)
    return img


def detail_tile(rng: np.random.Generator, amount: float) -> Image:
    """Multiplicative surface detail (leaf mottling, veins, grit) as uint8 around 128 = ×1."""
    w, h = DETAIL_TILE_PX
    n = (
        0.6 * fractal_noise(rng, (h, w), 0.7)
        + 0.5 * fractal_noise(rng, (h, w), 2.0, 4.0, 0.5 * np.pi)
        + 0.4 * fractal_noise(rng, (h, w), 5.0)
    )
    g = np.clip(128.0 * (1.0 + amount * n / 1.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
