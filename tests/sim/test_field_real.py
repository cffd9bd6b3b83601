"""What real fields have: gaps in one row only, planter passes and guess rows, lodged stalks
leaning into the lanes, tall weeds with stems, a sustained slope."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.field import CORN_STALK, STURDY_WEED_HEIGHT_M, Field, generate_field
from sim.scenario import ScenarioError, scenario_from_dict


def _field(**sections: dict) -> Field:
    data: dict = {"seed": 5, "base": "late-straight", "rows": {"row_length_m": 30.0}}
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    return generate_field(scenario_from_dict(data))


def _lateral(f: Field, xy: np.ndarray) -> np.ndarray:
    x, y, h = f.centre.at(np.asarray([f.centre.locate(px, py)[0] for px, py in xy]))
    return -(xy[:, 0] - x) * np.sin(h) + (xy[:, 1] - y) * np.cos(h)


def _longest_bare_m(f: Field, row: int) -> float:
    e = _lateral(f, f.stalk_xy)
    mine = np.abs(e - f.row_offset(row, f.stalk_s)) < 0.15
    return float(np.max(np.diff(np.sort(f.stalk_s[mine]))))


LONG_GAPS = {"rate_per_m": 0.0, "long_rate_per_m": 0.3, "long_length_min_m": 2.0}


@pytest.mark.parametrize("side", ["left", "right"])
def test_gaps_in_one_row_only(side: str) -> None:
    f = _field(gaps={**LONG_GAPS, "rows": side})
    gappy = f.left_row if side == "left" else f.right_row
    assert _longest_bare_m(f, gappy) > 2.0
    for row in range(len(f.row_offsets_m)):
        if row != gappy:
            assert _longest_bare_m(f, row) < 1.0, f"row {row} has a gap"


def test_gaps_in_both_rows_is_every_row() -> None:
    f = _field(gaps={**LONG_GAPS, "rows": "both"})
    assert all(_longest_bare_m(f, row) > 2.0 for row in range(len(f.row_offsets_m)))


def _passes(lane: str) -> Field:
    return _field(
        rows={"count": 8, "planter_rows": 4, "guess_row_offset_m": 0.1, "lane": lane},
        crop={"row_spacing_jitter_m": 0.0, "row_wander_m": 0.06},
    )


def test_a_guess_row_lane_is_wider_and_its_rows_wander_apart() -> None:
    f = _passes("guess-row")
    s = np.linspace(0.0, 30.0, 200)
    width = f.row_offset(f.left_row, s) - f.row_offset(f.right_row, s)
    assert np.mean(width) == pytest.approx(0.86, abs=0.03)
    assert np.ptp(width) > 0.02  # two passes, two wanders
    # Within a pass the rows keep the planter's spacing exactly: they move together.
    inside = f.row_offset(f.left_row + 1, s) - f.row_offset(f.left_row, s)
    np.testing.assert_allclose(inside, 0.76, atol=1e-9)


def test_an_in_pass_lane_has_the_planter_spacing_and_a_guess_row_elsewhere() -> None:
    f = _passes("in-pass")
    s = np.linspace(0.0, 30.0, 200)
    width = f.row_offset(f.left_row, s) - f.row_offset(f.right_row, s)
    np.testing.assert_allclose(width, 0.76, atol=1e-9)
    gaps = np.diff(f.row_offsets_m)
    assert np.sum(np.isclose(gaps, 0.86)) == 2 and np.sum(np.isclose(gaps, 0.76)) == 5


def test_planter_keys_need_passes() -> None:
    with pytest.raises(ScenarioError, match=r"rows\.planter_rows"):
        scenario_from_dict({"rows": {"guess_row_offset_m": 0.1}})
    with pytest.raises(ScenarioError, match=r'rows\.lane = "guess-row"'):
        scenario_from_dict({"rows": {"planter_rows": 1}})


def test_lodged_stalks_lean_into_the_lanes_and_are_obstacles_there() -> None:
    upright = _field()
    lodged = _field(crop={"lodged_per_m": 0.5})
    assert upright.stalk_obstacle_id is None
    ids = lodged.stalk_obstacle_id
    assert ids is not None and ids.max() > 5
    # Obstacle circles reach into the robot's lane, away from both of its rows.
    e = _lateral(lodged, lodged.stalk_xy[ids >= 0])
    assert np.sum(np.abs(e) < 0.2) > 5
    e_up = _lateral(upright, upright.stalk_xy)
    assert np.sum(np.abs(e_up) < 0.2) == 0
    # Drawn leaning: stalks of the rows whose tops are across the lane's centre line.
    assert _stalks_across_the_lane_centre(lodged) > 5
    assert _stalks_across_the_lane_centre(upright) == 0


def _stalks_across_the_lane_centre(f: Field) -> int:
    p = f.primitives
    stalks = p.straight & np.isin(p.colour, CORN_STALK) & (p.row >= 0)
    ends = p.points[stalks][:, [0, -1], :2].astype(np.float64)
    base, top = _lateral(f, ends[:, 0]), _lateral(f, ends[:, 1])
    return int(np.sum(np.sign(base) != np.sign(top)))


def test_tall_weeds_stand_on_stems_that_are_obstacles_short_ones_are_not() -> None:
    short = _field(ground={"weeds_per_m2": 1.0, "weed_height_m": 0.3})
    tall = _field(ground={"weeds_per_m2": 1.0, "weed_height_m": 1.6})
    assert short.stalk_obstacle_id is None
    ids = tall.stalk_obstacle_id
    assert ids is not None
    weeds = ids >= 0
    assert weeds.sum() > 20
    assert np.all(tall.stalk_height_m[weeds] >= STURDY_WEED_HEIGHT_M)
    weed_prims = tall.primitives.row == -1
    assert tall.primitives.points[weed_prims][:, :, 2].max() > 2.0  # up to twice the mean


def test_slope_sets_the_terrain_attitude() -> None:
    f = _field(
        ground={
            "slope_deg": 4.0,
            "side_slope_deg": -6.0,
            "roughness_roll_deg": 0.0,
            "roughness_pitch_deg": 0.0,
        }
    )
    roll, pitch = f.terrain.attitude(10.0, 0.1)
    # left side down is the camera's right side up (roll −); uphill ahead is nose up (pitch −)
    assert roll == pytest.approx(math.radians(-6.0))
    assert pitch == pytest.approx(math.radians(-4.0))
