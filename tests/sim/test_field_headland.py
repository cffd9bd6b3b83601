"""Row ends and headlands: plants stop at the row's end, the ground runs on beyond it for
``rows.headland_m`` (the lane's line too), and the camera sees the rows end coming."""

from __future__ import annotations

import numpy as np
import pytest

from cropfollow.camera import Camera
from sim.field import generate_field
from sim.render import FrameEffects, Renderer
from sim.scenario import scenario_from_dict
from sim.world import pose_in_lane


def _field(headland_m: float):  # type: ignore[no-untyped-def]
    return generate_field(
        scenario_from_dict(
            {
                "seed": 4,
                "base": "early-straight",
                "rows": {"row_length_m": 20.0, "headland_m": headland_m},
                "ground": {"weeds_per_m2": 0.5},
            }
        )
    )


def test_plants_stop_at_the_row_end_and_the_line_runs_over_the_headland() -> None:
    f = _field(15.0)
    assert f.stalk_s.max() < 20.0 and f.primitives.s.max() < 20.0
    assert f.centre.s[-1] >= 35.0 - 1e-9
    x, y, _ = f.centre.at(32.0)
    s, e, _ = f.centre.locate(float(x), float(y) + 0.1)
    assert s == pytest.approx(32.0, abs=1e-6) and e == pytest.approx(0.1, abs=1e-6)
    assert _field(3.0).centre.s[-1] == pytest.approx(23.0, abs=0.03)


def _plant_share(f, s_m: float) -> float:  # type: ignore[no-untyped-def]
    """Share of green (plant) pixels in the middle of the frame, where the rows run ahead."""
    img = Renderer(f, Camera.default()).render(pose_in_lane(f, s_m, 0.5, 0.0), FrameEffects())
    b, g, r = (img[60:140, 100:220, i].astype(int) for i in range(3))
    return float(np.mean((g > r + 20) & (g > b + 10)))


def test_the_camera_sees_the_rows_end() -> None:
    f = _field(15.0)
    mid_row, near_end, beyond = (_plant_share(f, s) for s in (8.0, 19.0, 22.0))
    assert near_end < 0.7 * mid_row  # where a run ends (1 m short): open ground ahead
    assert beyond < 0.02  # on the headland, facing away from the rows: bare soil
