"""A frame's condition for the conditional error model: gaps in view, weedy lanes, clear."""

from __future__ import annotations

import numpy as np

from sim.error_conditions import GAP_IN_VIEW_M, VIEW_M, FrameConditions, LaneRows
from sim.field import generate_field
from sim.scenario import scenario_from_dict
from sim.world import SimWorld

NO_GAPS = {"rate_per_m": 0.0, "long_rate_per_m": 0.0}


def test_the_longest_bare_stretch_counts_the_window_edges() -> None:
    plants = np.array([1.0, 1.2, 1.4, 3.0, 3.2])
    assert abs(LaneRows.longest_bare_m(plants, 1.0, 3.2) - 1.6) < 1e-12
    assert LaneRows.longest_bare_m(plants, 3.2, 6.0) == 2.8  # no plant after 3.2
    assert LaneRows.longest_bare_m(np.array([]), 0.0, 2.0) == 2.0


def test_every_lane_plant_is_found_in_its_row_on_a_curved_field() -> None:
    sc = scenario_from_dict(
        {"base": "late-curved", "gaps": NO_GAPS, "seed": 4, "rows": {"row_length_m": 20.0}}
    )
    f = generate_field(sc)
    rows = LaneRows.of(f)
    want = sc.rows.row_length_m / sc.crop.plant_spacing_m
    for plants in (rows.left_s_m, rows.right_s_m):
        assert 0.8 * want < len(plants) < 1.2 * want
        # without gaps no lane row is bare for a metre anywhere
        assert LaneRows.longest_bare_m(plants, plants[0], plants[-1]) < GAP_IN_VIEW_M
    assert len(rows.left_s_m) + len(rows.right_s_m) < 0.75 * len(f.stalk_s)  # 4 rows: 2 ours


def test_conditions_clear_weeds_and_a_gap_in_view() -> None:
    clear = SimWorld(scenario_from_dict({"base": "late-straight", "gaps": NO_GAPS}))
    assert FrameConditions(clear)() == "clear"
    weedy = scenario_from_dict(
        {"base": "late-straight", "gaps": NO_GAPS, "ground": {"weeds_per_m2": 3.0}}
    )
    assert FrameConditions(SimWorld(weedy))() == "weeds"
    # a field with long gaps: somewhere along the row one is in view, and there a lane row
    # really is bare for a metre or more of what the camera sees
    gappy = scenario_from_dict(
        {
            "base": "late-straight",
            "seed": 9,
            "gaps": {"long_rate_per_m": 0.2, "long_length_min_m": 3.0, "long_length_max_m": 4.0},
            "ground": {"weeds_per_m2": 3.0},
        }
    )
    world = SimWorld(gappy)
    rows, cond = LaneRows.of(world.field), FrameConditions(world)
    seen = []
    for s in np.arange(1.0, 40.0, 1.0):
        world.place_in_lane(float(s))
        world.place_body(world.body.state.x_m, world.body.state.y_m, world.body.state.yaw_rad)
        c = cond()
        seen.append(c)
        cam = s + gappy.camera.forward_m
        bare = max(
            LaneRows.longest_bare_m(p, cam + VIEW_M[0], cam + VIEW_M[1])
            for p in (rows.left_s_m, rows.right_s_m)
        )
        assert (c == "gap") == (bare >= GAP_IN_VIEW_M), (s, c, bare)
    assert "gap" in seen and "weeds" in seen  # a gap outranks the weeds


def _leaf_frames(world: SimWorld, conditions: FrameConditions, steps: int) -> list[tuple]:
    """(seq, the frame's leaf or None, its condition) for every frame over ``steps`` ticks."""
    out = []
    for _ in range(steps):
        world.step()
        frame = world.camera.read()
        if frame is not None:
            leaf = world.frame_effects.lens_leaf
            out.append((frame.seq, None if leaf is None else leaf.cx, conditions()))
    return out


def test_a_leaf_over_the_lens_is_its_own_condition_with_or_without_pixels() -> None:
    sc = scenario_from_dict(
        {"base": "late-straight", "gaps": NO_GAPS, "camera": {"leaf_over_lens_per_min": 30.0}}
    )
    events = SimWorld(sc, render_frames=False, frame_events=True)
    seen = _leaf_frames(events, FrameConditions(events), 1000)
    assert {c for _, leaf, c in seen if leaf is not None} == {"occluded"}
    assert {c for _, leaf, c in seen if leaf is None} == {"clear"}
    assert 0.05 < np.mean([leaf is not None for _, leaf, _ in seen]) < 0.9
    # the same leaves, frame by frame, as a run with pixels of the same seed
    rendered = SimWorld(sc, render_frames=True)
    assert _leaf_frames(rendered, FrameConditions(rendered), 1000) == seen
    # a model fitted before the condition existed judges those frames by rows and weeds
    older = SimWorld(sc, render_frames=False, frame_events=True)
    assert {
        c for _, _, c in _leaf_frames(older, FrameConditions(older, occlusion=False), 1000)
    } == {"clear"}
    # no leaves configured: never occluded
    plain = SimWorld(
        scenario_from_dict({"base": "late-straight", "gaps": NO_GAPS}),
        frame_events=True,
        render_frames=False,
    )
    assert {c for _, _, c in _leaf_frames(plain, FrameConditions(plain), 300)} == {"clear"}
