"""Procedural crop fields: row centre lines, plants as stalks and leaves, weeds, terrain.

World frame: x east along the start of the rows, y north (left of a robot driving along
+x), z up, metres. The robot drives the middle lane; its centre line is the curve c(s)
parametrised by arc length s, with tangent heading θ(s) and curvature κ(s):

- straight: κ = 0;  arc: κ = 1/R (turning left);  S-curve: κ(s) = sin(2πs/P)/R.

Every row is an offset curve c(s) + o_i(s)·n(s), n the left normal, o_i its lateral offset
(nominal spacing, a per-row jitter and a slow wander). Everything the renderer draws is a
*primitive*: a polyline of ``SPINE_POINTS`` points in the world with a width in metres and
a palette colour; stalks are straight primitives, leaves arch. Primitives are sorted by s so
that a frame takes the visible ones as one slice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.scenario import Scenario

FloatArray = NDArray[np.float64]

CENTRE_DS_M = 0.02  # sampling step of the centre line
ROW_START_M = -2.0  # rows start a little behind s = 0 so the first frames see plants
SPINE_POINTS = 5
TEXTURE_PX = 512  # ground texture tile, periodic
TEXTURE_RES_M = 0.008  # metres per texture pixel: a 4.1 m tile
WANDER_WAVELENGTH_M = 9.0  # rows wander slowly, as a planter drifts
# A located point farther than this from its nearest centre-line sample is searched for over
# the whole line, not from a hint: the rows' curves (radius ≥ several metres) never come back
# within it of themselves, so the nearest sample near a hint is the nearest of all.
LOCATE_HINT_RANGE_M = 2.0
# Residue: the mean area of one residue line on the tile (8–45 px long, 1–3 px thick, as
# cv2.line draws it): 84.2 px, measured over 40,000 lines drawn alone (±0.3 px standard error).
# residue_line_count turns a cover into a count with it; tests/sim/test_field_residue.py
# measures the cover of whole tiles.
RESIDUE_LINE_AREA_PX = 84.2
RESIDUE_MAX_COVER = 0.95  # full cover would take endless lines; above this the soil shows 5%
# Weeds this tall or taller stand on a stem the body cannot push through (waterhemp, giant
# ragweed, pigweed: stems 1–3 cm thick at 1–3 m): they are obstacles for stalk contact.
STURDY_WEED_HEIGHT_M = 0.8
WEED_STEM_DIAMETER_M = 0.015
# A tall weed's leaves are a share of a rosette's of its height (a 1.8 m waterhemp or giant
# ragweed has leaves of 0.2–0.4 m, a few centimetres wide), spread up the stem.
TALL_WEED_LEAF_SHARE = 0.2
TALL_WEED_LEAF_WIDTH_M = 0.05
# A leaning stalk is an obstacle where it is lower than the body: TerraSentia stands about
# 0.35 m tall (approximate; its mast above is thin), so the part of a stalk below this height
# is what it runs into. Design choice, with a few centimetres of margin.
LODGED_CONTACT_HEIGHT_M = 0.4
# Below this height a lodged stalk is a 2–3 cm log on the soil that the wheels (TerraSentia's
# are about 0.17 m across, approximate) climb over: not an obstacle. Design choice.
LODGED_CLIMB_HEIGHT_M = 0.06
LODGED_CONTACT_STEP_M = 0.04  # obstacle circles every this far along a lodged stalk's lean
# Independent random streams (np.random.default_rng([seed, N])) for the features added after
# the main stream was fixed: their draws leave every older field as it was.
LODGED_STREAM = 11
PLANTER_STREAM = 12

# Palette indices. Colours are BGR; the renderer scales them by the frame's lighting.
PALETTE_BGR = np.array(
    [
        # corn leaves: dark, mid, light, sunlit, yellowing
        (38, 92, 52),
        (44, 120, 66),
        (60, 150, 88),
        (92, 190, 130),
        (70, 160, 150),
        # corn stalks: green, pale, brown base
        (60, 150, 110),
        (95, 175, 150),
        (60, 95, 115),
        # soybean leaves: dark, mid, light, sunlit
        (40, 105, 60),
        (48, 135, 78),
        (70, 165, 110),
        (110, 205, 160),
        # weeds: bright yellow-green, mid
        (60, 185, 150),
        (50, 150, 110),
        # tassel
        (120, 180, 200),
    ],
    dtype=np.float32,
)
CORN_LEAF = (0, 1, 2, 3, 4)
CORN_STALK = (5, 6, 7)
SOY_LEAF = (8, 9, 10, 11)
WEED = (12, 13)
TASSEL = 14


@dataclass(frozen=True)
class CentreLine:
    """The lane's centre line sampled every CENTRE_DS_M: arc length, position, heading."""

    s: FloatArray
    x: FloatArray
    y: FloatArray
    heading: FloatArray
    curvature: FloatArray

    def at(self, s: FloatArray | float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position and heading at arc length s (linear interpolation)."""
        return (
            np.interp(s, self.s, self.x),
            np.interp(s, self.s, self.y),
            np.interp(s, self.s, self.heading),
        )

    @cached_property
    def _xy(self) -> tuple[list[float], list[float]]:
        """The samples as Python floats: a hinted search touches a few, without numpy."""
        return self.x.tolist(), self.y.tolist()

    def nearest_index(self, x: float, y: float, near_s: float | None = None) -> int:
        """Index of the centre-line sample nearest (x, y). With ``near_s`` (where the point
        was a moment ago) the search walks downhill from there instead of scanning the whole
        line: the same sample (the first of equals, as np.argmin), since the squared distance
        is unimodal along the line within LOCATE_HINT_RANGE_M of it."""
        if near_s is not None:
            xs, ys = self._xy
            last = len(xs) - 1
            i = min(max(round((near_s - self._s_list[0]) / CENTRE_DS_M), 0), last)
            dx, dy = xs[i] - x, ys[i] - y
            d2 = dx * dx + dy * dy
            while i < last:  # uphill in s while that is closer
                dx, dy = xs[i + 1] - x, ys[i + 1] - y
                nxt = dx * dx + dy * dy
                if not nxt < d2:
                    break
                i, d2 = i + 1, nxt
            while i > 0:  # downhill in s while closer or as close (np.argmin keeps the first)
                dx, dy = xs[i - 1] - x, ys[i - 1] - y
                prv = dx * dx + dy * dy
                if not prv <= d2:
                    break
                i, d2 = i - 1, prv
            if d2 <= LOCATE_HINT_RANGE_M * LOCATE_HINT_RANGE_M:
                return i
        return int(np.argmin((self.x - x) ** 2 + (self.y - y) ** 2))

    def locate(self, x: float, y: float, near_s: float | None = None) -> tuple[float, float, float]:
        """(s, lateral offset e, tangent heading) of the nearest centre-line point; e left +.
        ``near_s``: a hint, the arc length the point was at a moment ago (see
        ``nearest_index``); the answer is the same with or without it."""
        i = self.nearest_index(x, y, near_s)
        xs, ys = self._xy
        ss = self._s_list
        # Refine on the segment next to the nearest sample.
        j = min(max(i, 1), len(ss) - 1)
        x0, y0, x1, y1 = xs[j - 1], ys[j - 1], xs[j], ys[j]
        dx, dy = x1 - x0, y1 - y0
        t = ((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy)
        if i == j and t > 1.0 and j + 1 < len(ss):
            j += 1
            x0, y0, x1, y1 = xs[j - 1], ys[j - 1], xs[j], ys[j]
            dx, dy = x1 - x0, y1 - y0
            t = ((x - x0) * dx + (y - y0) * dy) / (dx * dx + dy * dy)
        s = ss[j - 1] + t * (ss[j] - ss[j - 1])
        heading = math.atan2(dy, dx)
        px, py = x0 + t * dx, y0 + t * dy
        e = -(x - px) * math.sin(heading) + (y - py) * math.cos(heading)
        return float(s), float(e), heading

    @cached_property
    def _s_list(self) -> list[float]:
        return self.s.tolist()


def centre_line(scenario: Scenario) -> CentreLine:
    rows = scenario.rows
    # the lane's line runs on over the headland beyond the row end (open ground, no plants)
    s = np.arange(ROW_START_M - 1.0, rows.row_length_m + rows.headland_m + CENTRE_DS_M, CENTRE_DS_M)
    if rows.shape == "straight":
        kappa = np.zeros_like(s)
    elif rows.shape == "arc":
        kappa = np.full_like(s, 1.0 / rows.curve_radius_m)
    else:
        kappa = np.sin(2 * np.pi * s / rows.s_period_m) / rows.curve_radius_m
    kappa = np.where(s < 0, 0.0, kappa)  # the headland before the row start is straight
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * CENTRE_DS_M)])
    heading -= np.interp(0.0, s, heading)
    x = np.concatenate([[0.0], np.cumsum(np.cos(0.5 * (heading[1:] + heading[:-1])) * CENTRE_DS_M)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(0.5 * (heading[1:] + heading[:-1])) * CENTRE_DS_M)])
    x -= np.interp(0.0, s, x)
    y -= np.interp(0.0, s, y)
    return CentreLine(s, x, y, heading, kappa)


@dataclass(frozen=True)
class Terrain:
    """Smooth random roll and pitch of the ground under the robot, as functions of (s, e)."""

    roll_amp_rad: FloatArray
    pitch_amp_rad: FloatArray
    wavenumber: FloatArray  # rad/m
    phase_roll: FloatArray
    phase_pitch: FloatArray
    lateral_wavenumber: FloatArray
    # the sustained slope: roll right side down +, pitch nose down + (the camera's signs)
    roll_offset_rad: float = 0.0
    pitch_offset_rad: float = 0.0

    def attitude(self, s: float, e: float) -> tuple[float, float]:
        """(roll, pitch) in radians of the ground at (s, e): the sustained slope plus a sum
        of six sines, in Python floats (numpy's per-call cost is most of it at one point)."""
        roll, pitch = self.roll_offset_rad, self.pitch_offset_rad
        for k, k_lat, a_roll, ph_roll, a_pitch, ph_pitch in self._terms:
            arg = k * s + k_lat * e
            roll += a_roll * math.sin(arg + ph_roll)
            pitch += a_pitch * math.sin(arg + ph_pitch)
        return roll, pitch

    @cached_property
    def _terms(self) -> list[tuple[float, float, float, float, float, float]]:
        return list(
            zip(
                self.wavenumber.tolist(),
                self.lateral_wavenumber.tolist(),
                self.roll_amp_rad.tolist(),
                self.phase_roll.tolist(),
                self.pitch_amp_rad.tolist(),
                self.phase_pitch.tolist(),
                strict=True,
            )
        )


def terrain(scenario: Scenario, rng: np.random.Generator) -> Terrain:
    g = scenario.ground
    n = 6
    # Wavelengths spread around the typical bump length; amplitudes so that the std matches.
    wavelengths = g.roughness_wavelength_m * np.exp(rng.uniform(-0.8, 0.8, n))
    weights = rng.uniform(0.5, 1.0, n)
    weights /= np.sqrt(np.sum(weights**2) / 2.0)  # Σ a²/2 = 1: unit std
    return Terrain(
        roll_amp_rad=math.radians(g.roughness_roll_deg) * weights,
        pitch_amp_rad=math.radians(g.roughness_pitch_deg) * weights[::-1],
        wavenumber=2 * np.pi / wavelengths,
        phase_roll=rng.uniform(0, 2 * np.pi, n),
        phase_pitch=rng.uniform(0, 2 * np.pi, n),
        lateral_wavenumber=rng.uniform(-2.0, 2.0, n),
        # left side up is the camera's right side down (+ roll); uphill ahead is nose up
        roll_offset_rad=math.radians(g.side_slope_deg),
        pitch_offset_rad=-math.radians(g.slope_deg),
    )


@dataclass(frozen=True)
class Primitives:
    """Polylines to draw, sorted by the arc length ``s`` of the plant they belong to."""

    points: NDArray[np.float32]  # (N, SPINE_POINTS, 3) world metres
    width_m: NDArray[np.float32]  # (N,)
    colour: NDArray[np.int16]  # (N,) palette index
    s: NDArray[np.float64]  # (N,) sort key for culling
    lod_rank: NDArray[
        np.float32
    ]  # (N,) uniform in [0, 1): far away, only the lowest ranks are drawn
    row: NDArray[np.int8]  # (N,) row index, -1 for weeds in the lanes
    straight: NDArray[
        np.bool_
    ]  # (N,) a straight segment (stalks, soybean leaflets): drawn end to end


@dataclass(frozen=True)
class Field:
    """A generated field: geometry for the renderer, truth for labels, obstacles for contact."""

    scenario: Scenario
    centre: CentreLine
    row_offsets_m: FloatArray  # (K,) nominal offset of each row from the lane centre, left +
    row_wander: FloatArray  # (K, 3): amplitude m, wavenumber rad/m, phase
    left_row: int  # index of the row left of the robot's lane
    right_row: int
    primitives: Primitives
    stalk_xy: FloatArray  # (P, 2) plant bases, for contact and LiDAR
    stalk_radius_m: FloatArray  # (P,)
    stalk_height_m: FloatArray  # (P,)
    stalk_s: FloatArray  # (P,) sorted
    # the random stream's state where the ground texture is drawn from: the texture is made
    # when first asked for (rendering), not for runs that never render a frame
    texture_rng_state: dict[str, Any]
    terrain: Terrain
    # (P,) −1 for a plant standing in its row; an id ≥ 0 for an obstacle in a lane that a
    # person moves out of the way at an intervention (a tall weed, a lodged stalk: all the
    # circles of one share its id). None: no such obstacles.
    stalk_obstacle_id: NDArray[np.int64] | None = None

    @cached_property
    def ground_texture(self) -> NDArray[np.uint8]:
        """(TEXTURE_PX, TEXTURE_PX, 3) BGR, periodic: ``ground_texture`` from the saved
        stream, so the same as if it had been made with the field."""
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = self.texture_rng_state
        return ground_texture(self.scenario, rng)

    def row_offset(self, row: int, s: FloatArray | float) -> FloatArray:
        amp, k, phase = self.row_wander[row]
        return self.row_offsets_m[row] + amp * np.sin(k * np.asarray(s) + phase)

    @cached_property
    def _row_params(self) -> list[tuple[float, float, float, float]]:
        """(offset, wander amplitude, wavenumber, phase) of each row as Python floats."""
        return [
            (float(o), float(a), float(k), float(ph))
            for o, (a, k, ph) in zip(self.row_offsets_m, self.row_wander, strict=True)
        ]

    def row_offset_at(self, row: int, s_m: float) -> float:
        """``row_offset`` at one arc length, without numpy's per-call cost (every physics
        tick asks it); equal to it to the last bit or two of sin."""
        offset, amp, k, phase = self._row_params[row]
        return offset + amp * math.sin(k * s_m + phase)

    def lane_distances(self, s: float, e: float) -> tuple[float, float]:
        """(d_L, d_R): perpendicular distances from a point at (s, e) to the lane's rows."""
        return (
            self.row_offset_at(self.left_row, s) - e,
            e - self.row_offset_at(self.right_row, s),
        )

    @property
    def row_end_m(self) -> float:
        return self.scenario.rows.row_length_m


def _plant_positions(
    spacing: float, jitter: float, start: float, end: float, rng: np.random.Generator
) -> FloatArray:
    n = int((end - start) / spacing * 1.3) + 10
    steps = spacing * np.clip(1.0 + jitter * rng.standard_normal(n), 0.3, 3.0)
    s = start + rng.uniform(0, spacing) + np.cumsum(steps)
    return s[s < end]


def _gap_mask(s: FloatArray, scenario: Scenario, rng: np.random.Generator) -> NDArray[np.bool_]:
    """True where a plant survives (outside every emergence gap)."""
    g = scenario.gaps
    keep = np.ones(len(s), dtype=bool)
    length = scenario.rows.row_length_m - ROW_START_M
    for rate, lo, hi in (
        (g.rate_per_m, g.length_min_m, g.length_max_m),
        (g.long_rate_per_m, g.long_length_min_m, g.long_length_max_m),
    ):
        count = rng.poisson(rate * length)
        starts = rng.uniform(ROW_START_M, scenario.rows.row_length_m, count)
        lengths = rng.uniform(lo, hi, count)
        for a, b in zip(starts, starts + lengths, strict=True):
            keep &= ~((s >= a) & (s < b))
    return keep


def _world(
    centre: CentreLine, s: FloatArray, lateral: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    x, y, h = centre.at(s)
    return x - lateral * np.sin(h), y + lateral * np.cos(h), h


def _arch(
    base: FloatArray, azimuth: FloatArray, length: FloatArray, rise: FloatArray, droop: FloatArray
) -> FloatArray:
    """Leaf spines: from ``base`` (N, 3) out along ``azimuth``, rising then arching down."""
    n = len(base)
    pts = np.empty((n, SPINE_POINTS, 3), dtype=np.float64)
    pts[:, 0] = base
    seg = length / (SPINE_POINTS - 1)
    for j in range(1, SPINE_POINTS):
        t = (j - 0.5) / (SPINE_POINTS - 1)
        elev = rise - droop * (0.5 * np.pi + rise) * t**1.5
        step = np.stack(
            [np.cos(elev) * np.cos(azimuth), np.cos(elev) * np.sin(azimuth), np.sin(elev)], axis=1
        )
        pts[:, j] = pts[:, j - 1] + seg[:, None] * step
    pts[:, :, 2] = np.maximum(pts[:, :, 2], 0.005)  # a leaf tip rests on the ground at worst
    return pts


def _straight(a: FloatArray, b: FloatArray) -> FloatArray:
    t = np.linspace(0.0, 1.0, SPINE_POINTS)[None, :, None]
    return a[:, None, :] + t * (b - a)[:, None, :]


def generate_field(scenario: Scenario) -> Field:
    """Build the field of a scenario; the same scenario (and seed) gives the same field."""
    rng = np.random.default_rng(scenario.seed)
    crop, rows = scenario.crop, scenario.rows
    centre = centre_line(scenario)
    k = rows.count
    nominal = (np.arange(k) - (k - 1) / 2.0) * crop.row_spacing_m
    right_row = (k - 1) // 2  # the lane is between the middle rows (left of centre when odd)
    left_row = right_row + 1
    nominal = nominal - 0.5 * (nominal[left_row] + nominal[right_row])
    offsets = nominal + crop.row_spacing_jitter_m * rng.standard_normal(k)
    wander = np.column_stack(
        [
            crop.row_wander_m * rng.uniform(0.3, 1.0, k),
            2 * np.pi / (WANDER_WAVELENGTH_M * rng.uniform(0.6, 1.6, k)),
            rng.uniform(0, 2 * np.pi, k),
        ]
    )
    if rows.planter_rows > 0:
        offsets, wander = _planter_passes(
            scenario, left_row, np.random.default_rng([scenario.seed, PLANTER_STREAM])
        )
    gap_row = {"both": None, "left": left_row, "right": right_row}[scenario.gaps.rows]
    lodged_rng = np.random.default_rng([scenario.seed, LODGED_STREAM])

    prim_pts: list[FloatArray] = []
    prim_w: list[FloatArray] = []
    prim_c: list[NDArray[np.int16]] = []
    prim_s: list[FloatArray] = []
    prim_row: list[NDArray[np.int8]] = []
    prim_straight: list[NDArray[np.bool_]] = []
    stalk_xy, stalk_r, stalk_h, stalk_s = [], [], [], []
    stalk_id: list[NDArray[np.int64]] = []  # obstacle ids, beside stalk_xy (see Field)
    next_id = 0

    def add(
        points: FloatArray, width: FloatArray, colour: NDArray[np.int_], s: FloatArray, row: int
    ) -> None:
        prim_row.append(np.full(len(points), row, np.int8))
        chord = points[:, -1] - points[:, 0]
        mid = points[:, SPINE_POINTS // 2] - points[:, 0]
        off = np.linalg.norm(np.cross(chord, mid), axis=1) / np.maximum(
            np.linalg.norm(chord, axis=1), 1e-9
        )
        prim_straight.append(off < 1e-4)
        prim_pts.append(points)
        prim_w.append(width)
        prim_c.append(colour.astype(np.int16))
        prim_s.append(s)

    for row in range(k):
        s = _plant_positions(
            crop.plant_spacing_m, crop.plant_spacing_jitter, ROW_START_M, rows.row_length_m, rng
        )
        kept = _gap_mask(s, scenario, rng)
        if gap_row is None or row == gap_row:
            s = s[kept]
        n = len(s)
        if n == 0:
            continue
        first_primitive = len(prim_pts)
        amp, kw, ph = wander[row]
        lateral = (
            offsets[row] + amp * np.sin(kw * s + ph) + crop.plant_offset_m * rng.standard_normal(n)
        )
        x, y, tangent = _world(centre, s, lateral)
        height = crop.plant_height_m * np.clip(
            1 + crop.plant_height_jitter * rng.standard_normal(n), 0.3, 2.0
        )
        base = np.column_stack([x, y, np.zeros(n)])
        stalk_xy.append(np.column_stack([x, y]))
        stalk_id.append(np.full(n, -1, np.int64))
        stalk_r.append(np.full(n, 0.5 * crop.stalk_diameter_m))
        stalk_s.append(s)
        # The side of the lane this row's leaves face: across the row, towards both lanes.
        across = tangent + 0.5 * np.pi
        if crop.kind == "corn":
            lean = rng.normal(0, 0.03, (n, 2))
            top = base + np.column_stack([lean[:, 0] * height, lean[:, 1] * height, height])
            stalk_h.append(height)
            colour = np.where(rng.random(n) < 0.5, CORN_STALK[0], CORN_STALK[1])
            if scenario.crop.growth_stage == "late":
                # Brown at the base, green above: two primitives per stalk.
                mid = base + (top - base) * 0.12
                add(
                    _straight(base, mid),
                    np.full(n, crop.stalk_diameter_m * 1.2),
                    np.full(n, CORN_STALK[2]),
                    s,
                    row,
                )
                add(_straight(mid, top), np.full(n, crop.stalk_diameter_m), colour, s, row)
                tassel_top = top + np.column_stack(
                    [rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), np.full(n, 0.25)]
                )
                add(_straight(top, tassel_top), np.full(n, 0.012), np.full(n, TASSEL), s, row)
            else:
                add(_straight(base, top), np.full(n, crop.stalk_diameter_m), colour, s, row)
            m = crop.leaves_per_plant
            u = (np.arange(m) + 0.5) / m
            frac = np.clip(0.12 + 0.78 * u[None, :] + rng.normal(0, 0.03, (n, m)), 0.05, 0.95)
            attach = base[:, None, :] + (top - base)[:, None, :] * frac[:, :, None]
            plant_az = across[:, None] + (1 - crop.leaf_across_row) * rng.uniform(
                -0.5 * np.pi, 0.5 * np.pi, (n, 1)
            )
            az = plant_az + np.pi * (np.arange(m)[None, :] % 2) + rng.normal(0, 0.35, (n, m))
            # Middle leaves are the longest; the youngest at the top are short.
            profile = 0.55 + 0.45 * np.sin(np.pi * np.clip(u * 1.15, 0, 1))[None, :]
            length = (
                crop.leaf_length_m
                * profile
                * np.clip(1 + 0.15 * rng.standard_normal((n, m)), 0.5, 1.5)
            )
            rise = np.radians(crop.leaf_rise_deg) + rng.normal(0, 0.15, (n, m))
            droop = crop.leaf_droop * np.clip(1 + 0.2 * rng.standard_normal((n, m)), 0.3, 1.7)
            spines = _arch(
                attach.reshape(-1, 3), az.ravel(), length.ravel(), rise.ravel(), droop.ravel()
            )
            # Higher leaves catch more light.
            shade = (frac.ravel() * 3.2 + rng.normal(0, 0.7, n * m)).astype(int)
            shade = np.clip(shade + _sun_side(az.ravel(), scenario), 0, 3)
            yellow = rng.random(n * m) < 0.04
            colour = np.where(yellow, CORN_LEAF[4], np.asarray(CORN_LEAF)[shade])
            width = crop.leaf_width_m * np.clip(1 + 0.15 * rng.standard_normal(n * m), 0.5, 1.5)
            add(spines, width, colour, np.repeat(s, m), row)
        else:  # soybean: a bushy clump of broad leaflets on short stems
            stalk_h.append(height * 0.7)
            m = crop.leaves_per_plant
            stems_top = base + np.column_stack(
                [rng.normal(0, 0.02, n), rng.normal(0, 0.02, n), height * 0.7]
            )
            add(
                _straight(base, stems_top),
                np.full(n, crop.stalk_diameter_m),
                np.full(n, CORN_STALK[0]),
                s,
                row,
            )
            # Leaflets on a dome around the plant, reaching further across the row.
            az = rng.uniform(0, 2 * np.pi, (n, m))
            reach = (
                height[:, None]
                * (0.25 + 0.5 * rng.random((n, m)))
                * (1 + crop.leaf_across_row * np.abs(np.cos(az - across[:, None])))
            )
            z = height[:, None] * np.clip(
                0.45
                + 0.55 * np.sqrt(rng.random((n, m)))
                - 0.3 * (reach / (height[:, None] + 1e-9)) ** 2,
                0.05,
                1.0,
            )
            centre_pts = base[:, None, :] + np.stack(
                [reach * np.cos(az), reach * np.sin(az), z], axis=2
            )
            leaf_dir = az + rng.normal(0, 0.6, (n, m))
            tilt = rng.normal(0, 0.3, (n, m))
            half = (
                0.5 * crop.leaf_length_m * np.clip(1 + 0.2 * rng.standard_normal((n, m)), 0.5, 1.5)
            )
            d = np.stack(
                [np.cos(leaf_dir) * np.cos(tilt), np.sin(leaf_dir) * np.cos(tilt), np.sin(tilt)],
                axis=2,
            )
            a = (centre_pts - half[:, :, None] * d).reshape(-1, 3)
            b = (centre_pts + half[:, :, None] * d).reshape(-1, 3)
            spines = _straight(a, b)
            spines[:, :, 2] = np.maximum(spines[:, :, 2], 0.005)
            shade = (z / (height[:, None] + 1e-9) * 3.0 + rng.normal(0, 0.6, (n, m))).astype(int)
            shade = np.clip(shade.ravel() + _sun_side(az.ravel(), scenario), 0, 3)
            width = crop.leaf_width_m * np.clip(1 + 0.2 * rng.standard_normal(n * m), 0.5, 1.5)
            add(spines, width, np.asarray(SOY_LEAF)[shade], np.repeat(s, m), row)
        if crop.lodged_per_m > 0:
            xy, radius, top_z, at_s, plant = _lodge(
                scenario,
                s,
                base,
                tangent,
                height,
                prim_pts[first_primitive:],
                prim_s[first_primitive:],
                lodged_rng,
            )
            stalk_xy.append(xy)
            stalk_r.append(radius)
            stalk_h.append(top_z)
            stalk_s.append(at_s)
            stalk_id.append(next_id + plant)
            next_id += int(plant.max(initial=-1)) + 1

    # Weeds: low rosettes in the lanes.
    g = scenario.ground
    lane_area = (rows.row_length_m - ROW_START_M) * crop.row_spacing_m * max(k - 1, 1)
    n_weeds = rng.poisson(g.weeds_per_m2 * lane_area)
    if n_weeds:
        s = rng.uniform(ROW_START_M, rows.row_length_m, n_weeds)
        lane = rng.integers(0, max(k - 1, 1), n_weeds)
        mid = 0.5 * (offsets[lane] + offsets[np.minimum(lane + 1, k - 1)])
        lateral = mid + rng.uniform(-0.32, 0.32, n_weeds) * crop.row_spacing_m
        x, y, _ = _world(centre, s, lateral)
        m = 4  # leaves per weed rosette
        base = np.repeat(np.column_stack([x, y, np.full(n_weeds, 0.01)]), m, axis=0)
        h = g.weed_height_m * np.clip(1 + 0.3 * rng.standard_normal(n_weeds), 0.3, 2.0)
        length = np.repeat(h * 1.2, m) * rng.uniform(0.6, 1.0, n_weeds * m)
        spines = _arch(
            base,
            rng.uniform(0, 2 * np.pi, n_weeds * m),
            length,
            rng.uniform(0.5, 1.2, n_weeds * m),
            np.full(n_weeds * m, 0.6),
        )
        sturdy = h >= STURDY_WEED_HEIGHT_M
        if sturdy.any():
            # A tall weed: its leaves spread up a stem (not a rosette metres wide), and the
            # stem is an obstacle. No extra draws: fields without tall weeds stay as they were.
            tall = np.repeat(sturdy, m)
            up = np.tile((np.arange(m) + 1.0) / (m + 1), n_weeds)
            spines = spines.copy()
            lift = (up * np.repeat(h, m))[:, None] * tall[:, None]
            spines[:, :, 2] += lift
            start = spines[:, :1, :]
            spines[tall] = start[tall] + TALL_WEED_LEAF_SHARE * (spines[tall] - start[tall])
        width = np.where(sturdy, TALL_WEED_LEAF_WIDTH_M, np.maximum(h * 0.12, 0.01))
        add(
            spines,
            np.repeat(width, m),
            rng.choice(np.asarray(WEED), n_weeds * m),
            np.repeat(s, m),
            -1,
        )
        if sturdy.any():
            foot = np.column_stack([x[sturdy], y[sturdy], np.zeros(int(sturdy.sum()))])
            top = foot + np.column_stack([np.zeros((len(foot), 2)), h[sturdy]])
            add(
                _straight(foot, top),
                np.full(len(foot), WEED_STEM_DIAMETER_M),
                np.full(len(foot), WEED[1]),
                s[sturdy],
                -1,
            )
            stalk_xy.append(foot[:, :2])
            stalk_r.append(np.full(len(foot), 0.5 * WEED_STEM_DIAMETER_M))
            stalk_h.append(h[sturdy])
            stalk_s.append(s[sturdy])
            stalk_id.append(next_id + np.arange(len(foot), dtype=np.int64))
            next_id += len(foot)

    points = np.concatenate(prim_pts).astype(np.float32)
    s_all = np.concatenate(prim_s)
    order = np.argsort(s_all, kind="stable")
    primitives = Primitives(
        points=points[order],
        width_m=np.concatenate(prim_w).astype(np.float32)[order],
        colour=np.concatenate(prim_c)[order],
        s=s_all[order],
        lod_rank=rng.random(len(order)).astype(np.float32),
        row=np.concatenate(prim_row)[order],
        straight=np.concatenate(prim_straight)[order],
    )
    st_s = np.concatenate(stalk_s)
    st_order = np.argsort(st_s, kind="stable")
    return Field(
        scenario=scenario,
        centre=centre,
        row_offsets_m=offsets,
        row_wander=wander,
        left_row=left_row,
        right_row=right_row,
        primitives=primitives,
        stalk_xy=np.concatenate(stalk_xy)[st_order],
        stalk_radius_m=np.concatenate(stalk_r)[st_order],
        stalk_height_m=np.concatenate(stalk_h)[st_order],
        stalk_s=st_s[st_order],
        texture_rng_state=_skip_texture(scenario, rng),
        terrain=terrain(scenario, rng),
        stalk_obstacle_id=np.concatenate(stalk_id)[st_order] if next_id else None,
    )


def _planter_passes(
    scenario: Scenario, left_row: int, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Row offsets and wander when a planter of N rows sowed the field: the rows of one pass
    sit at the planter's spacing and move together (one offset jitter, one wander for the
    pass); the guess row between two passes is as wide as the driver's pass-to-pass aim made
    it (row spacing + ``guess_row_offset_m``). Rows are counted from the right; the robot's
    lane (rows left_row − 1 and left_row) sits in the middle of a pass, or between two."""
    crop, rows = scenario.crop, scenario.rows
    k, n = rows.count, rows.planter_rows
    first = left_row if rows.lane == "guess-row" else left_row - n // 2
    passes = np.floor_divide(np.arange(k) - first, n)
    gaps = np.full(k - 1, crop.row_spacing_m)
    gaps[passes[1:] != passes[:-1]] += rows.guess_row_offset_m
    nominal = np.concatenate([[0.0], np.cumsum(gaps)])
    nominal -= 0.5 * (nominal[left_row] + nominal[left_row - 1])
    ids, index = np.unique(passes, return_inverse=True)
    count = len(ids)
    shift = crop.row_spacing_jitter_m * rng.standard_normal(count)
    wander = np.column_stack(
        [
            crop.row_wander_m * rng.uniform(0.3, 1.0, count),
            2 * np.pi / (WANDER_WAVELENGTH_M * rng.uniform(0.6, 1.6, count)),
            rng.uniform(0, 2 * np.pi, count),
        ]
    )
    return nominal + shift[index], wander[index]


def _lodge(
    scenario: Scenario,
    s: FloatArray,
    base: FloatArray,
    tangent: FloatArray,
    height: FloatArray,
    points: list[FloatArray],
    prim_s: list[FloatArray],
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.int64]]:
    """Tip some of one row's plants (``s``, ``base``, ``tangent`` and ``height`` of each) over
    into a neighbouring lane: every primitive of such a plant (matched by its exact ``s``) is
    turned about the row's direction through its base, in place in ``points``. Returns the
    obstacle circles (xy, radius, height, s) along each lodged stalk where it is higher than
    LODGED_CLIMB_HEIGHT_M and lower than LODGED_CONTACT_HEIGHT_M, so the body runs into it,
    and which lodged plant (0, 1, …) each circle belongs to."""
    crop = scenario.crop
    n = len(s)
    count = min(n, int(rng.poisson(crop.lodged_per_m * (s[-1] - s[0]))))
    pick = np.sort(rng.choice(n, count, replace=False))
    lean = np.radians(rng.uniform(crop.lodged_lean_min_deg, crop.lodged_lean_max_deg, count))
    side = np.where(rng.random(count) < 0.5, 1.0, -1.0)  # +1 into the lane on the left
    s_lodged = s[pick]
    for pts, ps in zip(points, prim_s, strict=True):
        hit = np.isin(ps, s_lodged)
        if not hit.any():
            continue
        j = np.searchsorted(s_lodged, ps[hit])
        h = tangent[pick][j]
        axis = np.column_stack([np.cos(h), np.sin(h), np.zeros(len(j))])[:, None, :]
        angle = (-side * lean)[j][:, None, None]  # about the tangent: z turns towards ±left
        v = pts[hit] - base[pick][j][:, None, :]
        cross = np.cross(np.broadcast_to(axis, v.shape), v)
        dot = np.sum(axis * v, axis=2, keepdims=True)
        turned = v * np.cos(angle) + cross * np.sin(angle) + axis * dot * (1 - np.cos(angle))
        turned = base[pick][j][:, None, :] + turned
        turned[:, :, 2] = np.maximum(turned[:, :, 2], 0.005)
        pts[hit] = turned
    # Obstacles: along the lean where the stalk is higher than the wheels climb and lower
    # than the body, so the body runs into it there (a stalk flat on the soil is driven over).
    tan_lean = np.tan(np.minimum(lean, 1.55))
    start = LODGED_CLIMB_HEIGHT_M * tan_lean
    reach = np.minimum(height[pick] * np.sin(lean), LODGED_CONTACT_HEIGHT_M * tan_lean)
    steps = np.maximum(np.ceil((reach - start) / LODGED_CONTACT_STEP_M).astype(int), 0)
    owner = np.repeat(np.arange(count), steps)
    along = start[owner] + LODGED_CONTACT_STEP_M * (
        np.arange(len(owner)) - np.repeat(np.cumsum(steps) - steps, steps) + 0.5
    )
    along = np.minimum(along, reach[owner])
    h = tangent[pick][owner]
    normal = np.column_stack([-np.sin(h), np.cos(h)]) * side[owner][:, None]
    xy = base[pick][owner, :2] + along[:, None] * normal
    z = along / np.tan(np.maximum(lean[owner], 1e-3))
    return (
        xy,
        np.full(len(owner), 0.5 * crop.stalk_diameter_m),
        z,
        s[pick][owner],
        owner.astype(np.int64),
    )


def _skip_texture(scenario: Scenario, rng: np.random.Generator) -> dict[str, Any]:
    """Advance ``rng`` past the ground texture's draws without making it (its FFTs and
    lines are most of a field's generation); returns the state to make it from later."""
    state = rng.bit_generator.state
    ground_texture(scenario, rng, compose=False)
    return state


def _periodic_noise(
    rng: np.random.Generator,
    size: int,
    scale_px: float,
    stretch: float = 1.0,
    angle_rad: float = 0.0,
    compose: bool = True,
) -> NDArray[np.float32]:
    """Zero-mean, unit-std noise smoothed over ``scale_px``, periodic over the tile.

    ``stretch`` elongates the blobs by that factor along ``angle_rad`` (from the tile's +u
    axis, which is world +x, towards +v, world +y).
    """
    white = rng.standard_normal((size, size))
    if not compose:  # the draws only (``_skip_texture``)
        return np.zeros((0, 0), np.float32)
    f = np.fft.fftfreq(size)
    kx, ky = np.meshgrid(f, f)
    along = kx * math.cos(angle_rad) + ky * math.sin(angle_rad)
    across = -kx * math.sin(angle_rad) + ky * math.cos(angle_rad)
    filt = np.exp(-0.5 * ((along * stretch) ** 2 + across**2) * (2 * np.pi * scale_px) ** 2)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    return ((out - out.mean()) / (out.std() + 1e-12)).astype(np.float32)


def sun_strength(scenario: Scenario) -> float:
    """0 (overcast or sun on the horizon) to 1 (clear sky, sun above 30°): hard light."""
    light = scenario.lighting
    return (1.0 - light.overcast) * min(1.0, light.sun_elevation_deg / 30.0)


def _sun_side(azimuth: NDArray[np.float64], scenario: Scenario) -> NDArray[np.int_]:
    """+1 for a leaf pointing towards the sun in hard light, −1 away from it, else 0."""
    toward = np.cos(azimuth - math.radians(scenario.lighting.sun_azimuth_deg))
    return np.rint(sun_strength(scenario) * 1.4 * toward).astype(int)


def residue_line_count(cover: float) -> int:
    """Residue lines to draw on the tile for a share ``cover`` of it: lines dropped at random
    cover 1 − exp(−N·a/A) of a tile of area A (a the mean area of one), so N = −ln(1 − c)·A/a,
    with c capped at RESIDUE_MAX_COVER."""
    c = min(cover, RESIDUE_MAX_COVER)
    return round(-math.log1p(-c) * TEXTURE_PX * TEXTURE_PX / RESIDUE_LINE_AREA_PX)


def ground_texture(
    scenario: Scenario,
    rng: np.random.Generator,
    compose: bool = True,
    residue_mask: NDArray[np.uint8] | None = None,
) -> NDArray[np.uint8]:
    """A periodic tile of soil, clods, residue and (in sun) canopy shadow, BGR uint8.
    ``compose=False`` makes every random draw, in order, and none of the work (a blank tile):
    what ``_skip_texture`` advances the stream by. ``residue_mask`` (TEXTURE_PX², zeros):
    the residue lines are drawn into it too, 255 where residue lies (to measure its cover)."""
    import cv2

    g, light = scenario.ground, scenario.lighting
    size = TEXTURE_PX
    dry = np.array([118, 140, 165], np.float32)  # BGR light brown
    wet = np.array([48, 62, 82], np.float32)
    soil = dry + (wet - dry) * g.soil_moisture
    coarse, mid, fine = (_periodic_noise(rng, size, px, compose=compose) for px in (18, 4, 1.0))
    # Clods and stones: small bright and dark specks.
    specks = rng.random((size, size)) < 0.004
    speck_gain = rng.choice([0.6, 1.35], int(specks.sum()))
    img = np.zeros((size, size, 3), np.uint8)
    if compose:
        n = 0.55 * coarse + 0.3 * mid + 0.25 * fine
        tex = soil[None, None, :] * (1.0 + 0.16 * n[:, :, None])
        tex[specks] *= speck_gain[:, None]
        img = np.clip(tex, 0, 255).astype(np.uint8)
    # Residue: stalk and leaf fragments, drawn in each periodic copy so the tile wraps.
    count = residue_line_count(g.residue_cover)
    residue_colours = np.array([[130, 165, 185], [150, 180, 196], [105, 130, 150]], np.float32)
    for _ in range(count):
        length = rng.uniform(8, 45)
        angle = rng.uniform(0, np.pi)
        x0, y0 = rng.uniform(0, size, 2)
        shade = rng.integers(0, 3)
        brightness = rng.uniform(0.85, 1.1)
        thick = int(rng.integers(1, 4))
        if not compose:
            continue
        x1, y1 = x0 + length * np.cos(angle), y0 + length * np.sin(angle)
        colour = tuple(float(c) for c in residue_colours[shade] * brightness)
        for ox in (-size, 0, size):
            for oy in (-size, 0, size):
                a, b = (int(x0 + ox), int(y0 + oy)), (int(x1 + ox), int(y1 + oy))
                cv2.line(img, a, b, colour, thick)
                if residue_mask is not None:
                    cv2.line(residue_mask, a, b, 255, thick)
    # Shadows of leaves on the ground: dappled in sun, faint under cloud, long and cast along
    # the sun's azimuth when it is low; early plants cast only small ones.
    sun = sun_strength(scenario)
    stretch = float(
        np.clip(1.0 / math.tan(math.radians(max(light.sun_elevation_deg, 5.0))), 1.0, 4.0)
    )
    azimuth = math.radians(light.sun_azimuth_deg)
    early = scenario.crop.growth_stage == "early" and not scenario.canopy_closed
    if sun > 0.05:
        mask = _periodic_noise(rng, size, 6 if early else 10, stretch, azimuth, compose)
        detail = _periodic_noise(rng, size, 3, stretch, azimuth, compose)
        if not compose:
            return img
        mask += 0.5 * detail
        shadow = 1.0 - 0.45 * sun * (mask > (1.3 if early else 0.2))
        img = np.clip(img.astype(np.float32) * shadow[:, :, None], 0, 255).astype(np.uint8)
    return img
