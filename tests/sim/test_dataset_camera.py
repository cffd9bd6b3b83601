"""Datasets with a randomised camera (issue 16): mounts that vary per run within their ranges
and repeat for the seed, annotations that label back with the run's own camera, the mount
recorded in labels.csv, and a default dataset that is exactly what it was before."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from cropfollow.camera import Camera
from cropfollow.rows import label_from_annotation
from cropfollow_tools.cli import main
from sim.dataset import (
    CAMERA_COLUMNS,
    LABEL_COLUMNS,
    MOUNT_HEIGHT_M,
    MOUNT_HFOV_DEG,
    MOUNT_PITCH_DEG,
    MOUNT_ROLL_DEG,
    CameraMount,
    plan_runs,
    write_dataset,
)
from sim.scenario import load_scenario, scenario_from_dict

# The columns labels.csv had before the camera could be randomised.
COLUMNS_BEFORE = (
    "image,heading_deg,distance_ratio,run,crop,growth_stage,scenario,s_m,lane_width_m,"
    "roll_deg,pitch_deg"
)
# The first rows that the code before this change wrote for
# `cropfollow sim dataset --scenario early-straight --scenario late-curved --seed 4`
# (any --frames-per-run ≥ 2). An intended change to field generation or driving changes them.
ROWS_BEFORE = (
    "images/r0000_f00000.jpg,-5.2565,0.31417,0,corn,early,early-straight,1.877,0.7649,-0.4754,8.3309",
    "images/r0000_f00001.jpg,-16.6726,0.45700,0,corn,early,early-straight,2.119,0.7674,1.4306,11.6516",
)


def _scenarios():
    return [
        scenario_from_dict({"base": "early-straight", "rows": {"row_length_m": 12.0}}),
        scenario_from_dict({"base": "late-curved", "rows": {"row_length_m": 12.0}}),
    ]


def _rows(path: Path) -> list[dict[str, str]]:
    with (path / "labels.csv").open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _mounts(seed: int, runs: int) -> list[CameraMount]:
    specs = plan_runs(_scenarios(), runs, seed, 1, Path("unused"), "jpg", randomise_camera=True)
    return [s.mount for s in specs if s.mount is not None]


def test_mounts_vary_within_their_ranges_and_repeat_for_the_seed() -> None:
    mounts = _mounts(seed=7, runs=200)
    assert len(mounts) == 200
    assert mounts == _mounts(seed=7, runs=200)
    assert mounts != _mounts(seed=8, runs=200)
    for name, (lo, hi) in (
        ("height_m", MOUNT_HEIGHT_M),
        ("pitch_deg", MOUNT_PITCH_DEG),
        ("roll_deg", MOUNT_ROLL_DEG),
        ("hfov_deg", MOUNT_HFOV_DEG),
    ):
        values = np.array([getattr(m, name) for m in mounts])
        assert values.min() >= lo and values.max() <= hi, name
        # spread over the range, not one mount: within 10 % of each end
        assert values.min() < lo + 0.1 * (hi - lo) and values.max() > hi - 0.1 * (hi - lo), name
    assert (MOUNT_PITCH_DEG, MOUNT_ROLL_DEG, MOUNT_HEIGHT_M) == ((-5, 15), (-5, 5), (0.2, 0.6))
    # the option off plans exactly the runs it always did, without a mount
    plain = plan_runs(_scenarios(), 20, 7, 1, Path("unused"), "jpg")
    assert all(s.mount is None for s in plain)
    assert [s.scenario for s in plain] == [
        s.scenario
        for s in plan_runs(_scenarios(), 20, 7, 1, Path("unused"), "jpg", randomise_camera=True)
    ]


def test_mount_camera_has_the_field_of_view_and_keeps_the_frame() -> None:
    default = Camera.default()
    default_hfov = math.degrees(2 * math.atan(0.5 * default.width / default.fx))
    assert MOUNT_HFOV_DEG[0] < default_hfov < MOUNT_HFOV_DEG[1]
    for hfov in (80.0, default_hfov, 115.0):
        cam = CameraMount(0.3, 10.0, 0.0, hfov).camera()
        assert (cam.width, cam.height) == (320, 240)
        assert math.degrees(2 * math.atan(160 / cam.fx)) == pytest.approx(hfov, abs=1e-9)
        assert cam.fy / cam.fx == pytest.approx(default.fy / default.fx)
        assert (cam.cx, cam.cy) == (default.cx, default.cy)
    assert CameraMount(0.3, 10.0, 0.0, default_hfov).camera().fx == pytest.approx(default.fx)


def test_randomised_annotations_label_back_with_the_runs_camera(tmp_path) -> None:
    out = tmp_path / "ds"
    n = write_dataset(
        _scenarios(), 24, out, seed=11, workers=1, frames_per_run=6, randomise_camera=True
    )
    assert n == 24
    rows = _rows(out)
    anns = [json.loads(line) for line in (out / "annotations.jsonl").open()]
    assert tuple(rows[0]) == (*LABEL_COLUMNS, *CAMERA_COLUMNS)
    runs: dict[str, tuple[str, ...]] = {}
    wrong_with_default = 0
    for r, a in zip(rows, anns, strict=True):
        assert a["image"] == r["image"]
        image = cv2.imread(str(out / r["image"]))
        assert image.shape == (240, 320, 3)  # training input unchanged
        mount = CameraMount(
            float(r["camera_height_m"]),
            float(r["camera_pitch_deg"]),
            float(r["camera_roll_deg"]),
            float(r["camera_hfov_deg"]),
        )
        cam = Camera(
            float(r["camera_fx_px"]),
            float(r["camera_fy_px"]),
            float(r["camera_cx_px"]),
            float(r["camera_cy_px"]),
            320,
            240,
        )
        expected = mount.camera()
        assert cam.fx == pytest.approx(expected.fx, rel=1e-5)  # hfov is written to 1e-4°
        assert cam.fy == pytest.approx(expected.fy, rel=1e-5)
        label = label_from_annotation(a, cam)
        assert label.heading_deg == pytest.approx(float(r["heading_deg"]), abs=0.05)
        assert label.distance_ratio == pytest.approx(float(r["distance_ratio"]), abs=0.002)
        # the attitude found from the annotation is the mount's plus the terrain's (std 1°)
        assert label.roll_deg == pytest.approx(float(r["roll_deg"]), abs=0.05)
        assert label.pitch_deg == pytest.approx(float(r["pitch_deg"]), abs=0.05)
        assert abs(float(r["roll_deg"]) - mount.roll_deg) < 5.0
        assert abs(float(r["pitch_deg"]) - mount.pitch_deg) < 5.0
        try:
            other = label_from_annotation(a, Camera.default())
            if abs(other.heading_deg - float(r["heading_deg"])) > 0.05:
                wrong_with_default += 1
        except ValueError:
            wrong_with_default += 1
        runs.setdefault(r["run"], tuple(r[c] for c in CAMERA_COLUMNS))
        assert tuple(r[c] for c in CAMERA_COLUMNS) == runs[r["run"]]  # one mount per run
    assert len(runs) == 4 and len(set(runs.values())) == 4  # a different mount each run
    heights = [float(v[0]) for v in runs.values()]
    assert max(heights) - min(heights) > 0.02
    # the annotations were projected with the run's camera, not the default one
    assert wrong_with_default > len(rows) // 2


def test_randomised_dataset_repeats_for_the_seed(tmp_path) -> None:
    for name in ("a", "b"):
        write_dataset(
            _scenarios(),
            6,
            tmp_path / name,
            seed=2,
            workers=1,
            frames_per_run=3,
            randomise_camera=True,
        )
    for file in ("labels.csv", "annotations.jsonl", "images/r0001_f00002.jpg"):
        assert (tmp_path / "a" / file).read_bytes() == (tmp_path / "b" / file).read_bytes()


def test_default_dataset_is_unchanged(tmp_path) -> None:
    scenarios = [load_scenario("early-straight"), load_scenario("late-curved")]
    write_dataset(scenarios, 4, tmp_path / "plain", seed=4, workers=1, frames_per_run=2)
    write_dataset(
        scenarios,
        4,
        tmp_path / "off",
        seed=4,
        workers=1,
        frames_per_run=2,
        randomise_camera=False,
    )
    lines = (tmp_path / "plain" / "labels.csv").read_text().splitlines()
    assert lines[0] == COLUMNS_BEFORE  # no new columns without the option
    assert tuple(lines[1:3]) == ROWS_BEFORE
    for file in ("labels.csv", "annotations.jsonl", "images/r0001_f00001.jpg"):
        assert (tmp_path / "plain" / file).read_bytes() == (tmp_path / "off" / file).read_bytes()


def test_dataset_command_randomise_camera(tmp_path) -> None:
    small = tmp_path / "small.toml"
    small.write_text('base = "early-straight"\n[rows]\nrow_length_m = 10.0\n')
    out = tmp_path / "ds"
    args = ["sim", "dataset", "--scenario", str(small), "--count", "4", "--frames-per-run", "2"]
    assert (
        main([*args, "--workers", "1", "--seed", "3", "--randomise-camera", "--out", str(out)]) == 0
    )
    rows = _rows(out)
    assert len(rows) == 4 and set(CAMERA_COLUMNS) <= set(rows[0])
    assert len({r["camera_height_m"] for r in rows}) == 2  # two runs, two mounts
    plain = tmp_path / "plain"
    assert main([*args, "--workers", "1", "--seed", "3", "--out", str(plain)]) == 0
    assert not set(CAMERA_COLUMNS) & set(_rows(plain)[0])
