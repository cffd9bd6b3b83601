"""Count the long gaps a closed-loop run met and whether it crossed each in the lane
(issue 17's target: ≥ 90% of 5 m gaps crossed with no lane departure, no stalk contact and no
stop). The gaps are read from the run's own field: each row's plants, as generated."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.stats import beta

from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL, LoopResult
from sim.field import Field, generate_field
from sim.scenario import Scenario
from sim.world import START_S_M

# The slow measurements (the gap crossing, the one-row calibration) run the shipped model
# unless these name a candidate package and the key that signed it: how a network not shipped
# is measured with the same commands (models/README.md, sim-0.3).
MEASURE_MODEL_ENV = "CROPFOLLOW_MEASURE_MODEL"
MEASURE_KEY_ENV = "CROPFOLLOW_MEASURE_KEY"


def measured_model() -> tuple[Path, Path]:
    """(package, key) the slow measurements run: the shipped model, or the candidate that
    ``CROPFOLLOW_MEASURE_MODEL`` and ``CROPFOLLOW_MEASURE_KEY`` name (both, or neither)."""
    model, key = os.environ.get(MEASURE_MODEL_ENV), os.environ.get(MEASURE_KEY_ENV)
    if (model is None) != (key is None):
        raise ValueError(
            f"set both {MEASURE_MODEL_ENV} (a model package) and {MEASURE_KEY_ENV} (the public "
            "key that signed it), or neither to measure the shipped model"
        )
    if model is None or key is None:
        return DEFAULT_MODEL, DEFAULT_KEY
    return Path(model), Path(key)


LONG_GAP_M = 3.0  # [m] a stretch of row this long without a plant is a long gap (short: ≤ 0.9 m)
MARGIN_M = 1.0  # [m] an intervention this far before or after a gap counts against it
FIVE_M_GAP_M = 6.0  # [m] a gap (both rows' merged) up to this long is one of the "5 m gaps"
MIN_START_M = 3.0  # [m] gaps that begin sooner are in the first seconds of the run: not counted
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Gap:
    start_m: float  # along the run (the trace's distance), where the first row's gap begins
    end_m: float
    rows: tuple[str, ...]  # the rows missing somewhere in it ("left", "right")


@dataclass(frozen=True)
class GapOutcome:
    gap: Gap
    crossed: bool
    causes: tuple[str, ...]  # the interventions met in it (lane_departure, stalled, ...)


def row_gaps(field: Field, row: int, long_gap_m: float = LONG_GAP_M) -> list[tuple[float, float]]:
    """(start, end) in the field's arc length of each stretch of ``row`` with no plant for at
    least ``long_gap_m``."""
    s = field.stalk_s
    xy = field.stalk_xy
    centre_x, centre_y, tangent = field.centre.at(s)
    lateral = -(xy[:, 0] - centre_x) * np.sin(tangent) + (xy[:, 1] - centre_y) * np.cos(tangent)
    offsets = np.stack([field.row_offset(k, s) for k in range(len(field.row_offsets_m))])
    nearest = np.argmin(np.abs(offsets - lateral[None, :]), axis=0)
    own = np.sort(s[nearest == row])
    if len(own) < 2:
        return []
    holes = np.diff(own) >= long_gap_m
    return [(float(a), float(b)) for a, b in zip(own[:-1][holes], own[1:][holes], strict=True)]


def lane_gaps(scenario: Scenario, long_gap_m: float = LONG_GAP_M) -> list[Gap]:
    """The long gaps of the lane's two rows, in run distance, overlapping ones merged."""
    field = generate_field(scenario)
    spans = [
        (a - START_S_M, b - START_S_M, name)
        for name, row in (("left", field.left_row), ("right", field.right_row))
        for a, b in row_gaps(field, row, long_gap_m)
    ]
    merged: list[Gap] = []
    for a, b, name in sorted(spans):
        if merged and a <= merged[-1].end_m:
            last = merged.pop()
            rows = tuple(sorted(set(last.rows) | {name}))
            merged.append(Gap(last.start_m, max(last.end_m, b), rows))
        else:
            merged.append(Gap(a, b, (name,)))
    return merged


def gap_outcomes(result: LoopResult, scenario: Scenario) -> list[GapOutcome]:
    """Each long gap of the run's row field that the run drove past entirely (its end plus
    ``MARGIN_M``), from ``MIN_START_M`` on: crossed when no intervention (lane departure,
    stalk contact, a stop) fell within ``MARGIN_M`` of it."""
    if len(result.field_seeds) != 1:
        raise ValueError(
            f"gap counting reads one row's field; this run drove {len(result.field_seeds)} "
            "(use a distance shorter than the scenario's row)"
        )
    field_scenario = replace(scenario, seed=result.field_seeds[0])
    out = []
    for gap in lane_gaps(field_scenario):
        if gap.end_m + MARGIN_M > result.distance_m or gap.start_m < MIN_START_M:
            continue
        causes = tuple(
            iv["cause"]
            for iv in result.interventions
            if gap.start_m - MARGIN_M <= iv["s_m"] <= gap.end_m + MARGIN_M
        )
        out.append(GapOutcome(gap, not causes, causes))
    return out


def coast_from_line(result: LoopResult, gap: Gap, lead_m: float = 2.5) -> bool | None:
    """Whether the first coast of ``gap`` (from ``lead_m`` before it: the row is judged lost
    up to a metre and a rewind before its first plant is missed) started from the row
    memory's lane line; None when no coast started there."""
    starts = [c for c in result.coasts if gap.start_m - lead_m <= c["s_m"] <= gap.end_m]
    return bool(starts[0]["from_line"]) if starts else None


def share_interval(crossed: int, met: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact (Clopper–Pearson) interval on the share crossed."""
    if met <= 0 or not 0 <= crossed <= met:
        raise ValueError(f"need 0 ≤ crossed ≤ met and met > 0, got {crossed} of {met}")
    a = (1.0 - confidence) / 2.0
    lo = 0.0 if crossed == 0 else float(beta.ppf(a, crossed, met - crossed + 1))
    hi = 1.0 if crossed == met else float(beta.ppf(1.0 - a, crossed + 1, met - crossed))
    return lo, hi
