"""Field generation: rows where the scenario says, gaps, determinism, centre-line geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.field import centre_line, generate_field
from sim.scenario import load_scenario, scenario_from_dict


def _small(**sections) -> object:
    data = {"seed": 3, "rows": {"row_length_m": 20.0}}
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    return scenario_from_dict(data)


def test_same_seed_same_field_other_seed_other_field() -> None:
    a, b = generate_field(_small()), generate_field(_small())
    np.testing.assert_array_equal(a.primitives.points, b.primitives.points)
    np.testing.assert_array_equal(a.ground_texture, b.ground_texture)
    c = generate_field(_small().with_seed(4))
    assert not np.array_equal(a.stalk_xy[:50], c.stalk_xy[:50])


def test_rows_lie_at_their_spacing_and_plants_on_them() -> None:
    f = generate_field(
        _small(
            crop={
                "row_spacing_m": 0.76,
                "row_spacing_jitter_m": 0.0,
                "row_wander_m": 0.0,
                "plant_offset_m": 0.0,
            }
        )
    )
    lane = f.row_offsets_m[f.left_row] - f.row_offsets_m[f.right_row]
    assert lane == pytest.approx(0.76)
    assert np.diff(f.row_offsets_m) == pytest.approx(np.full(len(f.row_offsets_m) - 1, 0.76))
    # Every stalk base sits on one of the row lines.
    for x, y in f.stalk_xy[::37]:
        _, e, _ = f.centre.locate(x, y)
        assert np.min(np.abs(f.row_offsets_m - e)) < 1e-3


def test_gaps_remove_plants() -> None:
    dense = generate_field(_small(gaps={"rate_per_m": 0.0}))
    gappy = generate_field(
        _small(
            gaps={
                "rate_per_m": 0.0,
                "long_rate_per_m": 0.3,
                "long_length_min_m": 2.0,
                "long_length_max_m": 4.0,
            }
        )
    )
    assert len(gappy.stalk_xy) < 0.7 * len(dense.stalk_xy)
    # A long gap shows as a stretch of one row without stalks longer than 2 m.
    left = gappy.row_offsets_m[gappy.left_row]
    s_row = np.sort(gappy.stalk_s[np.abs(gappy.stalk_xy[:, 1] - left) < 0.1])
    assert np.max(np.diff(s_row)) > 2.0


def test_arc_centre_line_has_constant_radius() -> None:
    sc = scenario_from_dict(
        {"rows": {"shape": "arc", "curve_radius_m": 15.0, "row_length_m": 20.0}}
    )
    c = centre_line(sc)
    k = (c.s > 1) & (c.s < 19)
    # Points on an arc of radius R around (0, R).
    r = np.hypot(c.x[k], c.y[k] - 15.0)
    assert r == pytest.approx(np.full(k.sum(), 15.0), abs=1e-3)
    s, e, _ = c.locate(
        float(c.x[600]) - 0.1 * math.sin(c.heading[600]),
        float(c.y[600]) + 0.1 * math.cos(c.heading[600]),
    )
    assert e == pytest.approx(0.1, abs=1e-3) and s == pytest.approx(c.s[600], abs=1e-3)


def test_growth_stage_changes_plant_height() -> None:
    early = generate_field(load_scenario("early-straight"))
    late = generate_field(load_scenario("late-straight"))
    assert np.median(late.primitives.points[:, :, 2].max(axis=1)) > 3 * np.median(
        early.primitives.points[:, :, 2].max(axis=1)
    )
