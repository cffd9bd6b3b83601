"""Locating a point on the centre line from a hint gives the answer of the full search."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.field import centre_line
from sim.scenario import scenario_from_dict


@pytest.mark.parametrize("shape", ["straight", "arc", "s-curve"])
def test_hinted_locate_equals_the_full_search(shape: str) -> None:
    rows = {"row_length_m": 40.0, "shape": shape}
    if shape != "straight":
        rows["curve_radius_m"] = 9.0
    line = centre_line(scenario_from_dict({"base": "late-straight", "rows": rows}))
    rng = np.random.default_rng(0)
    for _ in range(2000):
        s = rng.uniform(-2.0, 42.0)
        x, y, h = line.at(s)
        lateral = rng.uniform(-1.5, 1.5)
        px, py = float(x - lateral * math.sin(h)), float(y + lateral * math.cos(h))
        hint = s + rng.choice([rng.normal(0.0, 0.05), rng.uniform(-3.0, 3.0), 100.0])
        full = line.locate(px, py)
        assert line.locate(px, py, hint) == full
        assert line.nearest_index(px, py, hint) == line.nearest_index(px, py)
        assert full[0] == pytest.approx(s, abs=0.2)
        assert full[1] == pytest.approx(lateral, abs=0.05)


def test_a_point_far_from_the_line_falls_back_to_the_full_search() -> None:
    line = centre_line(
        scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 20.0}})
    )
    # 5 m beside the row at s = 10: the hint is far off, the answer is still s = 10
    assert line.locate(10.0, 5.0, near_s=2.0) == line.locate(10.0, 5.0)
    assert line.locate(10.0, 5.0)[0] == pytest.approx(10.0, abs=1e-9)
