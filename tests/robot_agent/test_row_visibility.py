"""Row visibility: crop where perception puts a row, on drawn and on rendered frames."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cropfollow.camera import Camera, CameraPose
from cropfollow.keypoints import CameraGeometry
from robot_agent.row_visibility import (
    CANOPY_REFERENCE_MIN_RESULTS,
    CANOPY_REFERENCE_RESULTS,
    CANOPY_SIGMA_CEILING,
    CANOPY_SIGMA_RATIO,
    CANOPY_SIGMA_RISE,
    CanopySigmaReference,
    VisibilityConfig,
    canopy_closed,
    row_evidence,
    row_visibility,
    seen,
    unseen_rows,
    visibility_from_sigma,
)

CAMERA = Camera.default()
PITCH_DEG = 10.0
HEIGHT_M = 0.32
GEOMETRY = CameraGeometry(CAMERA, 0.0, PITCH_DEG)
W = 0.76
SOIL_BGR = (70, 95, 120)
SKY_BGR = (230, 200, 170)
LEAF_BGR = (40, 150, 60)
STALK_BGR = (40, 70, 95)  # brown like the soil (excess green ≈ 0)


def _frame(
    d: float,
    heading_deg: float,
    rows: tuple[bool, bool],
    *,
    canopy: bool,
    seed: int = 0,
    more_rows_m: tuple[float, ...] = (),
) -> np.ndarray:
    """Soil in perspective (texture stretched across, as a ground plane looks from 0.3 m up),
    sky or a leaf canopy in the top third, and plants drawn on the rows that exist: green
    tufts under an open sky, brown upright stalks under a canopy."""
    rng = np.random.default_rng(seed)
    h, w = CAMERA.height, CAMERA.width
    noise = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (9, 3), 0)
    img = np.clip(np.array(SOIL_BGR)[None, None] * (1 + 1.0 * noise[..., None]), 0, 255)
    img = img.astype(np.uint8)
    img[: h // 3] = LEAF_BGR if canopy else SKY_BGR
    pose = CameraPose(HEIGHT_M, 0.0, PITCH_DEG, heading_deg)
    laterals = [lat for there, lat in zip(rows, (d * W, -(1 - d) * W), strict=True) if there]
    for lateral in [*laterals, *more_rows_m]:
        for x in np.arange(0.3, 8.0, 0.18):
            top_m = 0.6 if canopy else 0.25
            base, top = CAMERA.project(pose.to_camera([[x, lateral, 0.0], [x, lateral, top_m]]))
            if not np.isfinite([base, top]).all():
                continue
            depth = float(pose.to_camera([[x, lateral, 0.0]])[0, 2])
            thick = max(1, round((0.025 if canopy else 0.08) * CAMERA.fx / depth))
            colour = STALK_BGR if canopy else LEAF_BGR
            p, q = tuple(int(v) for v in base), tuple(int(v) for v in top)
            cv2.line(img, p, q, colour, thick)
    return img


def test_both_rows_seen_and_a_missing_row_is_not() -> None:
    d, heading = 0.45, 3.0
    both = row_visibility(_frame(d, heading, (True, True), canopy=False), heading, d, GEOMETRY)
    assert both is not None and all(seen(v) for v in both), both
    no_left = row_visibility(_frame(d, heading, (False, True), canopy=False), heading, d, GEOMETRY)
    assert no_left is not None and not seen(no_left[0]) and seen(no_left[1]), no_left
    assert unseen_rows(no_left) == ("left",)
    no_right = _frame(d, heading, (True, False), canopy=False)
    assert unseen_rows(row_visibility(no_right, heading, d, GEOMETRY)) == ("right",)
    bare = _frame(d, heading, (False, False), canopy=False)
    assert unseen_rows(row_visibility(bare, heading, d, GEOMETRY)) == ("left", "right")


def test_under_a_closed_canopy_the_network_sigma_tells() -> None:
    """Leaves overhead and brown stalks: green tells nothing, so both rows' visibility comes
    from the network's σ of d, with the rows in the frame or without them."""
    for rows in ((True, True), (False, True)):
        img = _frame(0.45, 3.0, rows, canopy=True)
        assert canopy_closed(img)
        assert row_visibility(img, 3.0, 0.45, GEOMETRY) is None  # no σ: not measured
        confident = row_visibility(img, 3.0, 0.45, GEOMETRY, sigma_ratio=0.04)
        assert confident == (1.0, 1.0)
        unsure = row_visibility(img, 3.0, 0.45, GEOMETRY, sigma_ratio=0.1)
        assert unseen_rows(unsure) == ("left", "right")
    assert visibility_from_sigma(CANOPY_SIGMA_RATIO) == (0.5, 0.5)  # the threshold: ½


def _judged(ref: CanopySigmaReference, sigma: float) -> tuple[float, float]:
    """What the agent does with a closed-canopy result: perception's σ judgement, re-judged."""
    v = visibility_from_sigma(sigma)
    assert v is not None
    return ref.judge(v, sigma)


def test_a_weedy_fields_sigma_level_is_not_a_gap_but_a_jump_from_it_is() -> None:
    """Weedy soybean's σ of d sits near 0.057 with scatter past 0.08 on rows that are there:
    once the run has its level, those results see both rows; σ well above the level (both
    rows gone) still does not."""
    rng = np.random.default_rng(3)
    ref = CanopySigmaReference()
    early = _judged(ref, 0.085)  # no level yet: the fixed floor
    assert unseen_rows(early) == ("left", "right")
    weedy = np.clip(rng.normal(0.057, 0.012, 3 * CANOPY_REFERENCE_RESULTS), 0.02, None)
    assert np.mean(weedy > CANOPY_SIGMA_RATIO) > 0.02  # the floor alone would miss rows
    judged = [_judged(ref, float(x)) for x in weedy]
    level = float(np.median(weedy[-CANOPY_REFERENCE_RESULTS:]))
    bar = min(CANOPY_SIGMA_CEILING, CANOPY_SIGMA_RISE * level)
    assert CANOPY_SIGMA_RATIO < ref.threshold() == pytest.approx(bar, rel=0.06)
    late = judged[CANOPY_REFERENCE_RESULTS:]
    assert sum(bool(unseen_rows(v)) for v in late) / len(late) < 0.01
    assert unseen_rows(_judged(ref, 2.2 * level)) == ("left", "right")
    # a gap's results never join the level: a long one leaves the bar where it was
    before = ref.threshold()
    for _ in range(2 * CANOPY_REFERENCE_RESULTS):
        assert unseen_rows(_judged(ref, 2.2 * level)) == ("left", "right")
    assert ref.threshold() == before


def test_only_results_under_the_floor_join_the_level() -> None:
    """A level of 0.05 puts the bar at 0.085, between the floor and the ceiling: results at
    0.083 are unsure (judged seen against the bar) and never join, so the bar stays; a
    result offered without ``learn`` (a row held lost) does not join either."""
    ref = CanopySigmaReference()
    for _ in range(CANOPY_REFERENCE_RESULTS):
        _judged(ref, 0.05)
    bar = ref.threshold()
    assert bar == pytest.approx(CANOPY_SIGMA_RISE * 0.05)
    assert CANOPY_SIGMA_RATIO < bar < CANOPY_SIGMA_CEILING
    for _ in range(2 * CANOPY_REFERENCE_RESULTS):
        assert unseen_rows(_judged(ref, 0.083)) == ()  # unsure: seen against the bar
    assert ref.threshold() == bar
    v = visibility_from_sigma(0.07)
    assert v is not None
    for _ in range(2 * CANOPY_REFERENCE_RESULTS):
        ref.judge(v, 0.07, learn=False)
    assert ref.threshold() == bar
    for _ in range(CANOPY_REFERENCE_RESULTS):
        ref.judge(v, 0.07)
    assert ref.threshold() == CANOPY_SIGMA_CEILING  # 1.7 × 0.07 = 0.119, capped


def test_results_near_the_floor_cannot_raise_the_bar_past_its_cap() -> None:
    """A field where one row is often missing keeps σ just under the floor for long: only
    results perception saw both rows in join the level, and the bar never passes the ceiling,
    so both rows gone (σ ≈ 0.095) are still found."""
    ref = CanopySigmaReference()
    for sigma in np.linspace(0.06, 0.2, 4 * CANOPY_REFERENCE_RESULTS):
        _judged(ref, float(sigma))
    assert ref.threshold() <= CANOPY_SIGMA_CEILING
    assert unseen_rows(_judged(ref, 0.095)) == ("left", "right")


def test_a_clean_fields_level_leaves_the_fixed_floor() -> None:
    """Late corn (σ ≈ 0.038 with both rows there): RISE × level is under the floor, so the
    robot judges as perception did; what perception scripted as unseen stays unseen."""
    ref = CanopySigmaReference()
    for _ in range(CANOPY_REFERENCE_MIN_RESULTS):
        assert _judged(ref, 0.038) == (1.0, 1.0)
    assert ref.threshold() == CANOPY_SIGMA_RATIO
    assert _judged(ref, 0.09) == visibility_from_sigma(0.09)
    assert ref.judge((0.0, 1.0), 0.03) == (0.0, 1.0)  # a row seen missing stays missing
    with pytest.raises(ValueError, match="min_results"):
        CanopySigmaReference(results=10, min_results=20)
    with pytest.raises(ValueError, match="rise"):
        CanopySigmaReference(rise=0.5)


def test_the_check_looks_where_perception_puts_the_row() -> None:
    """A prediction 0.3 of a lane off puts the bands on soil: the rows are there, but not
    where perception says, and the check says so."""
    img = _frame(0.5, 0.0, (True, True), canopy=False)
    assert unseen_rows(row_visibility(img, 0.0, 0.5, GEOMETRY)) == ()
    assert "left" in unseen_rows(row_visibility(img, 0.0, 0.2, GEOMETRY))


def test_the_band_looks_at_the_ground_on_the_row_line() -> None:
    """Over a gap the band sees the soil just behind the row line, not the next row's plants
    further out (a taller band looked past the gap at them)."""
    img = _frame(0.5, 0.0, (True, True), canopy=False)
    assert not canopy_closed(img)
    left, right = row_evidence(img, 0.0, 0.5, GEOMETRY)
    assert left.pixels >= 40 and left.green > 0.14 and right.green > 0.14
    # the left row gone and the next row out (1.14 m left of the camera) still there
    beyond = _frame(0.5, 0.0, (False, True), canopy=False, more_rows_m=(1.5 * W,))
    left, _ = row_evidence(beyond, 0.0, 0.5, GEOMETRY)
    assert abs(left.green) < 0.05
    assert unseen_rows(row_visibility(beyond, 0.0, 0.5, GEOMETRY)) == ("left",)


def test_a_row_out_of_view_is_not_seen() -> None:
    # heading 60° (turned left across the lane): the right row's band lies outside the frame
    img = _frame(0.5, 0.0, (True, True), canopy=False)
    _, right = row_evidence(img, 60.0, 0.5, GEOMETRY)
    assert right.pixels < 40 and math.isnan(right.green)
    vis = row_visibility(img, 60.0, 0.5, GEOMETRY)
    assert vis is not None and vis[1] == 0.0


def test_bad_input_is_refused_with_a_message() -> None:
    with pytest.raises(ValueError, match="BGR frame"):
        row_visibility(np.zeros((240, 320), np.uint8), 0.0, 0.5, GEOMETRY)
    with pytest.raises(ValueError, match="lane width"):
        VisibilityConfig(lane_width_m=0.0)
    assert unseen_rows(None) == ()


def _rendered(scenario: str, seed: int, s_m: float) -> tuple[np.ndarray, float, float]:
    """A rendered frame of the closed loop's row-0 field for (scenario, seed), from the lane
    centre at ``s_m``, with the true heading and ratio (the check's own error, not the
    network's)."""
    from sim.closed_loop import LoopSpec, _scenario_for
    from sim.scenario import load_scenario
    from sim.world import SimWorld

    sc = _scenario_for(LoopSpec(load_scenario(scenario), seed=seed), 0)
    world = SimWorld(sc)
    world.place_in_lane(s_m)
    t = world.truth(annotation=False)
    return world.render(dt_s=1 / 15), t.heading_deg, t.distance_ratio


def test_rendered_early_field_with_a_long_gap_in_the_left_row() -> None:
    # early-long-gaps, seed 0: the left row is missing from 7.6 m to 20.6 m
    img, heading, d = _rendered("early-long-gaps", 0, 3.0)
    assert unseen_rows(row_visibility(img, heading, d, GEOMETRY)) == ()
    img, heading, d = _rendered("early-long-gaps", 0, 12.0)
    assert unseen_rows(row_visibility(img, heading, d, GEOMETRY)) == ("left",)
