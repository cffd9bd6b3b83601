"""Which of a lane's obstacles a robot of a given footprint can pass at all.

A lane obstacle (a tall weed's stem, the low part of a lodged stalk: ``Field.stalk_obstacle_id``
≥ 0) is *passable* when some line along the lane, at one lateral offset, takes the body's
footprint past it without touching it, any other stalk there (the rows' plants, other
obstacles) or the rows' lines. Otherwise it *blocks* the lane: no controller and no
perception gets that body past it, so a person must clear it (in the simulator, a
``stalk_contact`` intervention) — the floor under a field's intervention count.

The test is one straight line at a constant offset over the body's whole passage (the body
overlaps the obstacle from its first circle minus a body length to its last plus one), in
the lane's own frame (offsets across the centre line, so bends count as straight). A robot
could weave between obstacles closer together than a body length, so "blocked" is exact for
one obstacle alone (a lodged stalk is a line across the lane: the passage is a body length)
and conservative for clusters; the report says which obstacles were judged together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.field import Field

# Stalks this much beyond a body length either side of an obstacle still count for its
# passage: the body's ends reach them once both radii are added (stalks ≤ 2.5 cm across).
REACH_MARGIN_M = 0.05


@dataclass(frozen=True)
class LaneObstacle:
    """One obstacle in the robot's lane and the room beside it."""

    obstacle_id: int
    s_from_m: float  # its circles' arc lengths along the lane centre
    s_to_m: float
    e_from_m: float  # their lateral offsets from the lane centre, left +
    e_to_m: float
    # the widest room the body has on its best line, each side of the footprint: negative
    # (how far it is short) when the obstacle blocks the lane
    spare_m: float
    best_offset_m: float  # the body centre's offset on that line (left +)

    @property
    def passable(self) -> bool:
        return self.spare_m >= 0.0


@dataclass(frozen=True)
class Passability:
    """A field's lane obstacles between two arc lengths, for one footprint."""

    body_width_m: float
    body_length_m: float
    s_from_m: float
    s_to_m: float
    obstacles: tuple[LaneObstacle, ...]

    @property
    def blocking(self) -> int:
        return sum(not o.passable for o in self.obstacles)

    @property
    def passable(self) -> int:
        return sum(o.passable for o in self.obstacles)

    def line(self) -> str:
        n = len(self.obstacles)
        if n == 0:
            return "lane obstacles: none"
        return (
            f"lane obstacles: {n} in {self.s_to_m - self.s_from_m:.0f} m, {self.blocking} "
            f"blocking a {self.body_width_m:.2f} m wide body (no line past them), "
            f"{self.passable} passable"
        )


def lane_passability(
    field: Field,
    body_width_m: float,
    body_length_m: float,
    s_from_m: float = 0.0,
    s_to_m: float | None = None,
) -> Passability:
    """Every obstacle with a circle inside the robot's lane (between its two rows) whose
    circles start between ``s_from_m`` and ``s_to_m``, and whether the body can pass it."""
    if body_width_m <= 0 or body_length_m <= 0:
        raise ValueError(
            f"the body's width and length must be positive, got {body_width_m:g} m × "
            f"{body_length_m:g} m"
        )
    end = field.row_end_m if s_to_m is None else s_to_m
    ids = field.stalk_obstacle_id
    if ids is None:
        return Passability(body_width_m, body_length_m, s_from_m, end, ())
    s_all, e_all = _lane_frame(field)
    left = field.row_offset(field.left_row, s_all)
    right = field.row_offset(field.right_row, s_all)
    in_lane = (ids >= 0) & (e_all < left) & (e_all > right)
    found: list[LaneObstacle] = []
    for oid in np.unique(ids[in_lane]):
        mine = in_lane & (ids == oid)
        s0, s1 = float(s_all[mine].min()), float(s_all[mine].max())
        if not s_from_m <= s0 < end:
            continue
        spare, best = _room(field, s_all, e_all, s0, s1, body_width_m, body_length_m)
        found.append(
            LaneObstacle(
                int(oid),
                s0,
                s1,
                float(e_all[mine].min()),
                float(e_all[mine].max()),
                spare,
                best,
            )
        )
    return Passability(body_width_m, body_length_m, s_from_m, end, tuple(found))


def _lane_frame(field: Field) -> tuple[np.ndarray, np.ndarray]:
    """Each stalk circle's (s, e) in the lane's frame (arc length, offset from the centre)."""
    pos = [
        field.centre.locate(float(x), float(y), float(s))[:2]
        for (x, y), s in zip(field.stalk_xy, field.stalk_s, strict=True)
    ]
    arr = np.asarray(pos, dtype=np.float64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def _room(
    field: Field,
    s_all: np.ndarray,
    e_all: np.ndarray,
    s0: float,
    s1: float,
    width_m: float,
    length_m: float,
) -> tuple[float, float]:
    """(spare, offset): the widest clear line's room each side of the body and its offset,
    over the body's passage past [s0, s1] (a body length either side, and
    REACH_MARGIN_M): every circle the footprint can overlap there
    shuts the offsets within its radius plus half the body's width, and the rows' lines
    bound the lane (a gap in a row is not a way out of it)."""
    lo, hi = s0 - length_m - REACH_MARGIN_M, s1 + length_m + REACH_MARGIN_M
    window = np.linspace(lo, hi, 16)
    half = 0.5 * width_m
    top = float(field.row_offset(field.left_row, window).min()) - half
    bottom = float(field.row_offset(field.right_row, window).max()) + half
    near = (s_all >= lo) & (s_all <= hi)
    r = field.stalk_radius_m[near]
    shut = sorted(
        zip(e_all[near] - r - half, e_all[near] + r + half, strict=True),
        key=lambda iv: iv[0],
    )
    # the free intervals of [bottom, top] once the shut ones are taken out
    free: list[tuple[float, float]] = []
    at = bottom
    for a, b in shut:
        if a > at:
            free.append((at, min(a, top)))
        at = max(at, b)
        if at >= top:
            break
    if at < top:
        free.append((at, top))
    free = [(a, b) for a, b in free if b > a]
    if not free:
        # no clear line: how far the best one is short is the least overlap of a line with
        # the shut intervals, approximated on a fine grid of offsets
        grid = np.linspace(bottom, top, 201) if top > bottom else np.array([0.5 * (top + bottom)])
        short = np.full(len(grid), np.inf)
        lows = np.array([a for a, _ in shut])
        highs = np.array([b for _, b in shut])
        for i, g in enumerate(grid):
            inside = (lows < g) & (highs > g)
            short[i] = float(np.max(np.minimum(g - lows[inside], highs[inside] - g), initial=0.0))
        edge = np.maximum(grid - top, bottom - grid).clip(min=0.0)
        short = np.maximum(short, edge)
        i = int(np.argmin(short))
        return -float(short[i]), float(grid[i])
    a, b = max(free, key=lambda iv: iv[1] - iv[0])
    return 0.5 * (b - a), 0.5 * (a + b)
