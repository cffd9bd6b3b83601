"""The row-visibility thresholds measured on rendered frames with the shipped network's own φ
and d: false alarms on rows that are there (the standard suite) and hits on rows that are
not (long-gap fields). Prints the table docs/perception.md quotes:

    .venv/bin/python -m pytest tests/robot_agent/test_row_visibility_calibration.py -m slow -s
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL, LoopSpec, _scenario_for, sim_geometry
from sim.scenario import load_scenario, suite
from sim.world import SimWorld

FIELDS = 2  # fields per scenario (closed-loop seeds 100 and 101, row 0)
POSES = 30  # frames per field
PRESENT = 5  # plants of a row in 0.5–2.5 m ahead: the row is there
BAND_M = (0.5, 2.5)  # the check's near band


def _row_plants(world: SimWorld, s_m: float) -> tuple[int, int]:
    """Plants of the (left, right) row between BAND_M ahead of the camera."""
    f = world.field
    ss = f.stalk_s
    cx, cy, ch = f.centre.at(ss)
    counts = []
    for row in (f.left_row, f.right_row):
        off = f.row_offset(row, ss)
        near = np.hypot(
            f.stalk_xy[:, 0] - (cx - off * np.sin(ch)), f.stalk_xy[:, 1] - (cy + off * np.cos(ch))
        )
        sel = (near < 0.12) & (ss > s_m + BAND_M[0]) & (ss < s_m + BAND_M[1])
        counts.append(int(sel.sum()))
    return counts[0], counts[1]


def _place_near_centre(  # type: ignore[no-untyped-def]
    world: SimWorld, s: float, rng, offset_m: float, yaw_deg: float
) -> None:
    """Put the body at ``s`` along the row, a uniform draw within ±``offset_m`` of the lane
    centre and ±``yaw_deg`` of the row's direction."""
    f = world.field
    x, y, hdg = f.centre.at(s)
    centre = 0.5 * (float(f.row_offset(f.left_row, s)) + float(f.row_offset(f.right_row, s)))
    e = centre + rng.uniform(-offset_m, offset_m)
    yaw = float(hdg) + math.radians(rng.uniform(-yaw_deg, yaw_deg))
    world.place_body(float(x - e * math.sin(hdg)), float(y + e * math.cos(hdg)), yaw)


def _frames_near_centre(  # type: ignore[no-untyped-def]
    base, first_seed: int, rng, offset_m: float, yaw_deg: float, fields: int, poses: int
):
    """(world, frame, truth, IMU tilt) of ``poses`` frames in each of ``fields`` fields of
    ``base`` (closed-loop seeds from ``first_seed``, row 0), the body placed near the lane
    centre (``_place_near_centre``) at a uniform draw along the row."""
    for k in range(fields):
        world = SimWorld(_scenario_for(LoopSpec(base, seed=first_seed + k), 0))
        for _ in range(poses):
            s = rng.uniform(2.0, base.rows.row_length_m - 4.0)
            _place_near_centre(world, s, rng, offset_m, yaw_deg)
            image = world.render(dt_s=1 / 15)
            t = world.truth(annotation=False)
            yield world, image, t, (t.roll_deg, t.pitch_deg - base.camera.pitch_deg)


def _measure(names: list[str]) -> dict[str, dict[str, list[bool]]]:
    """Per scenario: 'present' (row there: not seen?), 'absent' (row missing: not seen?),
    'both_gone' (per frame with neither row: both not seen?) and 'canopy' (per frame: a
    closed canopy, where the network's σ of d decides)."""
    from robot_agent.perception import Perception
    from robot_agent.row_visibility import canopy_closed, unseen_rows

    rng = np.random.default_rng(5)
    out: dict[str, dict[str, list[bool]]] = {}
    for name in names:
        base = load_scenario(name)
        perception = Perception.from_file(
            DEFAULT_MODEL, [DEFAULT_KEY], geometry=sim_geometry(LoopSpec(base))
        )
        rec = out.setdefault(name, {"present": [], "absent": [], "canopy": [], "both_gone": []})
        for world, image, t, tilt in _frames_near_centre(base, 100, rng, 0.08, 6.0, FIELDS, POSES):
            rec["canopy"].append(canopy_closed(image))
            unseen = unseen_rows(perception.predict_image(image, 0.0, tilt).row_visibility)
            plants = _row_plants(world, t.s_m)
            for row, n in zip(("left", "right"), plants, strict=True):
                if n >= PRESENT:
                    rec["present"].append(row in unseen)
                elif n == 0:
                    rec["absent"].append(row in unseen)
            if max(plants) == 0:
                rec["both_gone"].append(len(unseen) == 2)
    return out


def _share(flags: list[bool]) -> str:
    return f"{np.mean(flags):.3f} of {len(flags)}" if flags else "–"


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")
def test_false_alarms_are_rare_on_the_standard_suite_and_gaps_are_found() -> None:
    standard = [s.name for s in suite("standard")]
    gaps = ["early-long-gaps", "late-long-gaps"]
    table = _measure(standard + gaps)
    print(
        "\nscenario | closed canopy (frames) | rows there, not seen | rows missing, not seen "
        "| frames without either row, both not seen"
    )
    for name, rec in table.items():
        print(
            f"{name} | {_share(rec['canopy'])} | {_share(rec['present'])} | "
            f"{_share(rec['absent'])} | {_share(rec['both_gone'])}"
        )
    present = [v for n in standard for v in table[n]["present"]]
    early_missing = table["early-long-gaps"]["absent"]
    late_missing = table["late-long-gaps"]["absent"]
    print(f"standard suite, rows there: {_share(present)} judged not seen")
    print(f"early-long-gaps, rows missing: {_share(early_missing)} judged not seen")
    print(f"late-long-gaps, rows missing: {_share(late_missing)} judged not seen")
    assert np.mean(present) <= 0.02  # per frame; safety judges a metre of frames
    assert np.mean(early_missing) >= 0.9
    # under a closed canopy one missing row rarely moves the network's σ (nor its d: it
    # kept the lane through such gaps); measured, not required


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")
def test_false_alarms_on_sim_dataset_frames_of_the_standard_suite(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """What ``cropfollow sim dataset --suite standard --count 400 --frames-per-run 25 --seed
    31 --format png`` writes (zig-zag drives, both rows in every field but the gaps'): the
    share of rows the check says it does not see, per scenario."""
    import csv

    import cv2

    from robot_agent.perception import Perception
    from robot_agent.row_visibility import unseen_rows
    from sim.dataset import write_dataset

    scenarios = suite("standard")
    pitch_by_name = {sc.name: sc.camera.pitch_deg for sc in scenarios}
    write_dataset(scenarios, 400, tmp_path, 31, workers=1, frames_per_run=25, image_format="png")
    perception = Perception.from_file(
        DEFAULT_MODEL, [DEFAULT_KEY], geometry=sim_geometry(LoopSpec(scenarios[0]))
    )
    by: dict[str, list[bool]] = {}
    with (tmp_path / "labels.csv").open() as fh:
        for row in csv.DictReader(fh):
            image = cv2.imread(str(tmp_path / row["image"]))
            mount = pitch_by_name[row["scenario"]]  # the frame's pitch is mount + terrain
            tilt = (float(row["roll_deg"]), float(row["pitch_deg"]) - mount)
            unseen = unseen_rows(perception.predict_image(image, 0.0, tilt).row_visibility)
            by.setdefault(row["scenario"], []).extend([r in unseen for r in ("left", "right")])
    print("\nscenario | rows judged not seen (sim dataset frames)")
    for name, flags in by.items():
        print(f"{name} | {_share(flags)}")
    every = [v for flags in by.values() for v in flags]
    print(f"all | {_share(every)}")
    assert np.mean(every) <= 0.02


# The closed-canopy σ level (robot_agent.row_visibility.CanopySigmaReference): frames near the
# lane centre, as the closed loop drives (±4 cm, ±3°), on fields of no suite and the standard
# suite's closed-canopy ones; never the held-out fields.
LEVEL_FIELDS = ("late-straight", "soybean-mid")
WIDE_FIELDS = ("soybean-mid-weedy", "late-long-gaps", "soybean-mid-long-gaps")  # 4 fields of 60


def _sigmas(name: str, fields: int, poses: int) -> dict[str, list[float]]:
    """σ of d on closed-canopy frames: 'there' (both rows there), 'gone' (neither)."""
    from robot_agent.perception import Perception
    from robot_agent.row_visibility import canopy_closed

    rng = np.random.default_rng(7)
    base = load_scenario(name)
    perception = Perception.from_file(
        DEFAULT_MODEL, [DEFAULT_KEY], geometry=sim_geometry(LoopSpec(base))
    )
    out: dict[str, list[float]] = {"there": [], "gone": []}
    for k in range(fields):
        world = SimWorld(_scenario_for(LoopSpec(base, seed=200 + k), 0))
        for s in np.linspace(2.0, base.rows.row_length_m - 4.0, poses):
            _place_near_centre(world, float(s), rng, 0.04, 3.0)
            image = world.render(dt_s=1 / 20)
            if not canopy_closed(image):
                continue
            t = world.truth(annotation=False)
            tilt = (t.roll_deg, t.pitch_deg - base.camera.pitch_deg)
            sigma = perception.predict_image(image, 0.0, tilt).sigma_ratio
            assert sigma is not None
            plants = _row_plants(world, t.s_m)
            if min(plants) >= PRESENT:
                out["there"].append(sigma)
            elif max(plants) == 0:
                out["gone"].append(sigma)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")
def test_the_closed_canopy_sigma_level_separates_weeds_from_gaps() -> None:
    """A weedy field's σ of d with both rows there passes its own bar (RISE times its median,
    at most CANOPY_SIGMA_CEILING) far less often than the fixed floor; with both rows gone
    σ's median is over the ceiling and over RISE times the same crop's clean level. Prints
    the table docs/perception.md quotes."""
    from robot_agent.row_visibility import (
        CANOPY_SIGMA_CEILING,
        CANOPY_SIGMA_RATIO,
        CANOPY_SIGMA_RISE,
    )

    table = {name: _sigmas(name, 2, 40) for name in LEVEL_FIELDS}
    table |= {name: _sigmas(name, 4, 60) for name in WIDE_FIELDS}
    print("\nscenario | both rows there: n, median, p99, share > 0.08 | both gone: n, median")
    for name, rec in table.items():
        there, gone = np.asarray(rec["there"]), np.asarray(rec["gone"])
        cells = f"{len(there)}, {np.median(there):.3f}, {np.percentile(there, 99):.3f}, "
        cells += f"{np.mean(there > CANOPY_SIGMA_RATIO):.3f}"
        gone_cells = f"{len(gone)}, {np.median(gone):.3f}" if len(gone) else "–"
        print(f"{name} | {cells} | {gone_cells}")
    weedy = np.asarray(table["soybean-mid-weedy"]["there"])
    bar = min(CANOPY_SIGMA_CEILING, CANOPY_SIGMA_RISE * float(np.median(weedy)))
    over_floor, over_bar = np.mean(weedy > CANOPY_SIGMA_RATIO), np.mean(weedy > bar)
    print(
        f"soybean-mid-weedy: bar {bar:.3f}; over the floor {over_floor:.3f}, over the bar {over_bar:.3f}"
    )
    assert over_bar <= 0.5 * over_floor  # at least half the weedy scatter over it is unsure
    for gaps, clean in (
        ("late-long-gaps", "late-straight"),
        ("soybean-mid-long-gaps", "soybean-mid"),
    ):
        level = np.median(table[clean]["there"])
        gone = np.median(table[gaps]["gone"])
        assert gone > max(CANOPY_SIGMA_CEILING, CANOPY_SIGMA_RISE * level), gaps
