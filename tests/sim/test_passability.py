"""Which lane obstacles a body can pass: the analysis agrees with the simulator's own contact
check (a passable obstacle's line clears every stalk, a blocking one's every line touches),
a narrower body has more room, and runs and reports count the interventions at blocking
obstacles and the ceiling they put on a suite."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from sim.closed_loop import BLOCKED_BGR, LoopSpec, run_loop, trajectory_plot
from sim.evaluation import EvalConfig, run_eval
from sim.field import Field, generate_field
from sim.passability import LaneObstacle, lane_passability
from sim.scenario import Scenario, scenario_from_dict
from sim.world import STALK_CONTACT, SimWorld

WIDTH_M = 0.32
LENGTH_M = 0.54


def _scenario(seed: int = 5, length_m: float = 30.0, **sections: dict) -> Scenario:
    data: dict = {"seed": seed, "base": "late-straight", "rows": {"row_length_m": length_m}}
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    return scenario_from_dict(data)


def _lodged(lean_min: float, lean_max: float, per_m: float = 0.3) -> Field:
    crop = {"lodged_per_m": per_m, "lodged_lean_min_deg": lean_min, "lodged_lean_max_deg": lean_max}
    return generate_field(_scenario(crop=crop))


def _touches_on_line(f: Field, o: LaneObstacle, offset_m: float, width_m: float) -> bool:
    """Does a body at ``offset_m`` from the lane centre, aligned with it, touch a stalk or
    cross a row's line anywhere on its passage past ``o`` (1 cm steps)? The simulator's own
    footprint test, not the analysis's intervals."""
    world = SimWorld(f.scenario, field=f, render_frames=False)
    world.body.body_width_m = width_m
    half_len = 0.5 * world.body.body_length_m
    for s in np.arange(o.s_from_m - half_len - 0.02, o.s_to_m + half_len + 0.02, 0.01):
        x, y, h = (float(v) for v in f.centre.at(s))
        px, py = x - offset_m * math.sin(h), y + offset_m * math.cos(h)
        world.place_body(px, py, h)
        lo, hi = np.searchsorted(f.stalk_s, [s - 1.0, s + 1.0])
        if world.body.footprint_contains(f.stalk_xy[lo:hi], f.stalk_radius_m[lo:hi]).any():
            return True
        left, right = f.row_offset(f.left_row, s), f.row_offset(f.right_row, s)
        if offset_m + 0.5 * width_m > left or offset_m - 0.5 * width_m < right:
            return True
    return False


def _check_against_contacts(f: Field, width_m: float = WIDTH_M) -> tuple[int, int]:
    p = lane_passability(f, width_m, LENGTH_M)
    for o in p.obstacles:
        if o.passable:
            assert not _touches_on_line(f, o, o.best_offset_m, width_m), o
        else:
            left = float(f.row_offset(f.left_row, o.s_from_m))
            right = float(f.row_offset(f.right_row, o.s_from_m))
            for e in np.arange(right, left, 0.01):
                assert _touches_on_line(f, o, float(e), width_m), (o, e)
    return p.blocking, p.passable


def test_stalks_fallen_across_the_lane_block_it_and_no_line_gets_past() -> None:
    # 50–60° from vertical: stalk below the body from 0.07–0.10 m to 0.48–0.69 m out of
    # its row (sim.field LODGED_*), more than a 0.76 m lane leaves beside a 0.32 m body
    f = _lodged(50.0, 60.0)
    blocking, passable = _check_against_contacts(f)
    assert blocking >= 3 and passable == 0


def test_stalks_leaning_a_little_leave_a_line_past_them() -> None:
    f = _lodged(30.0, 33.0)
    _, passable = _check_against_contacts(f)
    assert passable >= 3
    # alone, such a stalk (0.04–0.23 m out of its row) leaves a line past it; only two
    # within a body length of each other can shut the lane
    p = lane_passability(f, WIDTH_M, LENGTH_M)
    for o in p.obstacles:
        if not o.passable:
            others = [q for q in p.obstacles if q is not o]
            assert min(abs(q.s_from_m - o.s_from_m) for q in others) < LENGTH_M + 0.05


def test_tall_weed_stems_leave_room_beside_them_in_076_m_rows() -> None:
    f = generate_field(_scenario(ground={"weeds_per_m2": 0.5, "weed_height_m": 1.6}))
    blocking, passable = _check_against_contacts(f)
    assert passable >= 3 and blocking == 0


def test_a_narrower_body_has_more_room_and_a_lane_too_narrow_blocks_everything() -> None:
    f = _lodged(40.0, 60.0)
    wide = lane_passability(f, WIDTH_M, LENGTH_M)
    narrow = lane_passability(f, WIDTH_M - 0.1, LENGTH_M)
    assert len(wide.obstacles) >= 3
    by_id = {o.obstacle_id: o for o in narrow.obstacles}
    for o in wide.obstacles:
        if o.passable:
            assert by_id[o.obstacle_id].spare_m >= o.spare_m + 0.05 - 1e-9
    assert narrow.blocking <= wide.blocking
    assert lane_passability(f, 0.9, LENGTH_M).passable == 0  # wider than the lane
    with pytest.raises(ValueError, match="must be positive"):
        lane_passability(f, 0.0, LENGTH_M)


def test_no_lane_obstacles_in_a_plain_field() -> None:
    p = lane_passability(generate_field(_scenario()), WIDTH_M, LENGTH_M)
    assert p.obstacles == () and p.line() == "lane obstacles: none"


def _drive_the_centre(world: SimWorld) -> None:
    while not world.done:
        _, e, heading = world.lane_position()
        world.drive.command(0.6, -1.5 * e - 2.0 * heading)
        world.step()


def test_the_world_flags_contacts_at_blocking_obstacles() -> None:
    lodged = SimWorld(
        _scenario(
            crop={"lodged_per_m": 0.3, "lodged_lean_min_deg": 50.0, "lodged_lean_max_deg": 60.0}
        ),
        render_frames=False,
    )
    _drive_the_centre(lodged)
    contacts = [iv for iv in lodged.interventions if iv.cause == STALK_CONTACT]
    assert len(contacts) >= 3
    assert sum(iv.blocked for iv in contacts) >= len(contacts) - 1
    assert len(lodged.blocking_obstacles) >= sum(iv.blocked for iv in contacts)
    weeds = SimWorld(
        _scenario(ground={"weeds_per_m2": 0.5, "weed_height_m": 1.6}), render_frames=False
    )
    _drive_the_centre(weeds)
    assert any(iv.cause == STALK_CONTACT for iv in weeds.interventions)
    assert not any(iv.blocked for iv in weeds.interventions)  # it could have steered round


def test_a_run_and_the_evaluation_count_them_and_the_ceiling_they_put_on_a_suite(
    tmp_path,
) -> None:
    sc = _scenario(
        length_m=25.0,
        crop={"lodged_per_m": 0.2, "lodged_lean_min_deg": 50.0, "lodged_lean_max_deg": 60.0},
    )
    sc = replace(sc, name="lodged-test")
    r = run_loop(LoopSpec(sc, system="oracle", distance_m=20.0, fps=20.0))
    m = r.metrics
    lane = m["lane_obstacles"]
    assert lane["blocking"] >= 2
    # the oracle drives the centre: it meets each blocking obstacle once, and no other
    # intervention is at one
    assert m["blocked_interventions"] == lane["blocking"]
    assert sum(bool(iv.get("blocked")) for iv in r.interventions) == lane["blocking"]
    # the trajectory plot draws them in their own colour
    trajectory_plot(r, tmp_path / "run.png")
    img = cv2.imread(str(tmp_path / "run.png"))
    assert np.all(img == BLOCKED_BGR, axis=2).sum() > 100
    out = run_eval(
        EvalConfig(
            scenarios=(sc,), seeds=(0,), distance_m=20.0, studies=("headline",), workers=1,
            target_m=500.0,
        ),
        tmp_path,
    )  # fmt: skip
    h = out["headline"]
    assert h["blocking_obstacles"] >= 2
    assert h["ceiling_m_per_intervention"] == pytest.approx(
        h["distance_m"] / h["blocking_obstacles"]
    )
    assert h["blocked_interventions"] <= h["interventions"]
    text = (tmp_path / "report.md").read_text()
    assert "block every line the robot's body can take" in text
    assert "out of reach on these fields for any robot of this footprint" in text
    row = next(line for line in text.splitlines() if line.startswith("| lodged-test"))
    assert f"{h['blocking_obstacles']} blocking" in row
