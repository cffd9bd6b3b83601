"""Datasets with a randomised camera: mounts, sensor modes and lenses that vary per
run within their ranges and repeat for the seed, annotations that label back with the run's
own camera, the camera recorded in labels.csv and rebuilt from it, frames that are what the
lens records, and a default dataset that is exactly what it was before."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import sim.dataset
from cropfollow.camera import Camera, CameraError
from cropfollow.rows import label_from_annotation
from cropfollow_tools.cli import main
from sim.dataset import LABEL_COLUMNS, plan_runs, write_dataset
from sim.dataset_camera import (
    CAMERA_COLUMNS,
    LENS_K1,
    LENS_K2_PER_K1,
    LENS_TANGENTIAL_MAX,
    MOUNT_HEIGHT_M,
    MOUNT_HFOV_DEG,
    MOUNT_PITCH_DEG,
    MOUNT_ROLL_DEG,
    SENSOR_MODES,
    CameraMount,
    LensRemap,
    camera_from_row,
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
    # every sensor mode is drawn, and the lens: barrel up to LENS_K1, k2 tied to k1
    assert {(m.width_px, m.height_px, m.pixel_aspect) for m in mounts} == set(SENSOR_MODES)
    k1 = np.array([m.k1 for m in mounts])
    assert k1.min() >= LENS_K1[0] and k1.max() <= LENS_K1[1]
    assert k1.min() < -0.27 and k1.max() > -0.03
    ratio = np.array([m.k2 for m in mounts]) / -k1
    assert ratio.min() >= LENS_K2_PER_K1[0] and ratio.max() <= LENS_K2_PER_K1[1]
    tangential = np.array([[m.p1, m.p2] for m in mounts])
    assert np.abs(tangential).max() <= LENS_TANGENTIAL_MAX
    assert np.abs(tangential).max() > 0.8 * LENS_TANGENTIAL_MAX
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
    assert not CameraMount(0.3, 10.0, 0.0, 100.0).camera().has_distortion


@pytest.mark.parametrize("hfov", [80.0, 115.0])
@pytest.mark.parametrize(("k1", "k2"), [(-0.3, 0.045), (-0.1, 0.035), (0.0, 0.0)])
@pytest.mark.parametrize("mode", [(640, 360, 1.0), (320, 240, None)])
def test_mount_field_of_view_is_the_lenss(hfov, k1, k2, mode) -> None:
    """The rays recorded at the frame's left and right edges are hfov apart, the lens's
    distortion counted; the principal point keeps its place in the frame."""
    width, height, aspect = mode
    cam = CameraMount(0.3, 10.0, 0.0, hfov, width, height, aspect, k1, k2).camera()
    assert (cam.width, cam.height) == (width, height)
    assert cam.fy / cam.fx == pytest.approx(aspect or Camera.default().fy / Camera.default().fx)
    assert (cam.cx + 0.5) / width == pytest.approx((Camera.default().cx + 0.5) / 320)
    edges = np.array([[cam.cx - 0.5 * width, cam.cy], [cam.cx + 0.5 * width, cam.cy]])
    left, right = (cam.undistort_px(edges) - [cam.cx, cam.cy])[:, 0] / cam.fx
    assert math.degrees(math.atan(right) - math.atan(left)) == pytest.approx(hfov, abs=1e-6)


def test_lens_remap_moves_each_point_where_the_lens_records_it() -> None:
    """Dots drawn on a pinhole canvas land, after the remap, at ``distort_px`` of their
    pinhole position; the canvas holds every recorded pixel's source."""
    cam = CameraMount(0.3, 10.0, 0.0, 112.0, 640, 480, 1.0, -0.3, 0.05, 8e-4, -6e-4).camera()
    lens = LensRemap(cam)
    assert lens.canvas.width > cam.width and lens.canvas.height > cam.height
    assert (lens.canvas.fx, lens.canvas.fy) == (cam.fx, cam.fy)
    assert not lens.canvas.has_distortion
    left, top = lens.offset_px
    assert (lens.canvas.cx - cam.cx, lens.canvas.cy - cam.cy) == pytest.approx((left, top))
    assert lens.map_x.min() >= 0 and lens.map_x.max() <= lens.canvas.width - 1
    assert lens.map_y.min() >= 0 and lens.map_y.max() <= lens.canvas.height - 1
    # a grid of Gaussian dots at pinhole pixels over the frame, corners included
    gx, gy = np.meshgrid(np.linspace(10, 630, 7), np.linspace(10, 470, 5))
    recorded_at = np.column_stack([gx.ravel(), gy.ravel()])
    pinhole = cam.undistort_px(recorded_at)
    ys, xs = np.mgrid[0 : lens.canvas.height, 0 : lens.canvas.width].astype(float)
    canvas = np.zeros(xs.shape)
    for x, y in pinhole + np.array([left, top]):
        canvas += 250.0 * np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2 * 3.0**2))
    frame = lens.apply(np.clip(canvas, 0, 255).astype(np.uint8)).astype(float)
    assert frame.shape == (480, 640)
    for x, y in recorded_at:
        x0, y0 = round(x), round(y)
        win = frame[y0 - 6 : y0 + 7, x0 - 6 : x0 + 7]
        wy, wx = np.mgrid[y0 - 6 : y0 + 7, x0 - 6 : x0 + 7]
        centroid = (np.sum(win * wx) / win.sum(), np.sum(win * wy) / win.sum())
        assert centroid == pytest.approx((x, y), abs=0.3)
    # without the lens the corner dots would have landed far from there
    assert np.abs(pinhole - recorded_at).max() > 20.0
    with pytest.raises(ValueError, match="canvas frame is 640x480"):
        lens.apply(np.zeros((480, 640), np.uint8))


def test_camera_from_row() -> None:
    mount = CameraMount(0.41, 3.0, -2.0, 97.0, 424, 240, 1.0, -0.2, 0.05, 4e-4, -2e-4)
    cam = mount.camera()
    row = {"image": "a.jpg", "heading_deg": "1.0", **mount.columns(cam)}
    rebuilt = camera_from_row(row)
    assert rebuilt is not None
    for key in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"):
        assert getattr(rebuilt, key) == pytest.approx(getattr(cam, key), rel=1e-6, abs=1e-9)
    assert (rebuilt.width, rebuilt.height) == (424, 240)
    # no camera columns: a default dataset's row
    assert camera_from_row({"image": "a.jpg", "heading_deg": "1.0"}) is None
    # rows written by --randomise-camera before sizes and lenses: 320x240 pinhole frames
    old = {k: v for k, v in row.items() if not k.startswith(("camera_k", "camera_p"))}
    del old["camera_width_px"], old["camera_height_px"]
    before = camera_from_row(old)
    assert before is not None and (before.width, before.height) == (320, 240)
    assert not before.has_distortion and before.fx == pytest.approx(cam.fx)
    with pytest.raises(CameraError, match="camera_k1 must be a number"):
        camera_from_row({**row, "camera_k1": "barrel"})
    with pytest.raises(CameraError, match="camera_width_px must be a whole number"):
        camera_from_row({**row, "camera_width_px": "424.5"})
    with pytest.raises(CameraError, match="no camera_cy_px"):
        camera_from_row({k: v for k, v in row.items() if k != "camera_cy_px"})
    with pytest.raises(CameraError, match="camera k2 must be a finite"):
        camera_from_row({**row, "camera_k2": "nan"})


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
    sizes: set[tuple[int, int]] = set()
    wrong_with_default = 0
    for r, a in zip(rows, anns, strict=True):
        assert a["image"] == r["image"]
        cam = camera_from_row(r)
        assert cam is not None and cam.has_distortion
        image = cv2.imread(str(out / r["image"]))
        assert image.shape == (cam.height, cam.width, 3)  # the run's sensor mode
        assert a["image_size"] == [cam.width, cam.height]
        sizes.add((cam.width, cam.height))
        mount = CameraMount(
            float(r["camera_height_m"]),
            float(r["camera_pitch_deg"]),
            float(r["camera_roll_deg"]),
            float(r["camera_hfov_deg"]),
            cam.width,
            cam.height,
            cam.fy / cam.fx,
            cam.k1,
            cam.k2,
            cam.p1,
            cam.p2,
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
    assert len(sizes) >= 2  # and sensor modes vary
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
    for r in rows:
        cam = camera_from_row(r)
        assert cam is not None and cv2.imread(str(out / r["image"])).shape[:2] == (
            cam.height,
            cam.width,
        )
    assert len({r["camera_height_m"] for r in rows}) == 2  # two runs, two mounts
    plain = tmp_path / "plain"
    assert main([*args, "--workers", "1", "--seed", "3", "--out", str(plain)]) == 0
    assert not set(CAMERA_COLUMNS) & set(_rows(plain)[0])
    assert all(camera_from_row(r) is None for r in _rows(plain))


# A strong wide-angle lens on a camera pitched well down, so that the horizon runs far above
# the principal point, where the lens bends it most.
STRONG_LENS = CameraMount(0.5, 14.0, 0.0, 110.0, 640, 480, 1.0, -0.3, 0.06, 0.0, 0.0)


def _sky_boundary(image: np.ndarray) -> np.ndarray:
    """Per column, the y of the edge between the sky at the top and what is below it."""
    b, r = image[..., 0].astype(int), image[..., 2].astype(int)
    sky = (b > r + 25) & (b > 120)
    return np.argmax(~sky, axis=0).astype(float) - 0.5


def test_frames_are_what_the_lens_records(tmp_path, monkeypatch) -> None:
    """The sky's edge in a written frame follows the annotation's (pinhole) horizon taken
    through the row's camera's distortion — a curve — and not the straight pinhole line;
    the row lines bow away from the image centre, as barrel distortion (k1 < 0) bends them."""
    monkeypatch.setattr(sim.dataset, "draw_camera_mount", lambda rng: STRONG_LENS)
    # seedlings well below the camera, so that nothing hides the horizon
    scenario = scenario_from_dict(
        {
            "base": "early-straight",
            "rows": {"row_length_m": 10.0},
            "crop": {"plant_height_m": 0.08, "leaf_length_m": 0.04},
        }
    )
    out = tmp_path / "ds"
    write_dataset([scenario], 3, out, seed=1, workers=1, randomise_camera=True)
    rows = _rows(out)
    anns = [json.loads(line) for line in (out / "annotations.jsonl").open()]
    assert len(rows) == 3
    for r, a in zip(rows, anns, strict=True):
        cam = camera_from_row(r)
        assert cam is not None and cam.k1 == pytest.approx(-0.3)
        edge = _sky_boundary(cv2.imread(str(out / r["image"])))
        # the annotation's horizon is clipped to the pinhole frame; the lens sees more of it
        (x0, y0), (x1, y1) = a["horizon"]
        wide_x = np.linspace(-0.5 * cam.width, 1.5 * cam.width, 4000)
        horizon = np.column_stack([wide_x, y0 + (wide_x - x0) * (y1 - y0) / (x1 - x0)])
        xs = np.arange(cam.width, dtype=float)
        curved = cam.distort_px(horizon)
        order = np.argsort(curved[:, 0])
        through_lens = np.interp(xs, curved[order, 0], curved[order, 1])
        order = np.argsort(horizon[:, 0])
        pinhole = np.interp(xs, horizon[order, 0], horizon[order, 1])
        # shape, not offset: the ground ends a little short of the true horizon
        lens_err = edge - through_lens - np.median(edge - through_lens)
        pinhole_err = edge - pinhole - np.median(edge - pinhole)
        assert np.median(np.abs(lens_err)) < 1.0
        assert np.median(np.abs(pinhole_err)) > 2.0
        # the lens bends it: far from the chord between its ends, bowed up (away from the
        # centre, the horizon being above it)
        chord = np.interp(xs, [xs[0], xs[-1]], [through_lens[0], through_lens[-1]])
        assert (chord - through_lens).max() > 8.0
        assert np.abs(edge - np.interp(xs, [xs[0], xs[-1]], [edge[0], edge[-1]])).max() > 8.0
        # barrel: a row line's middle lies farther from the centre than its chord's
        centre = np.array([cam.cx, cam.cy])
        for key in ("left_row", "right_row"):
            p, q = np.array(a[key])
            ends = cam.distort_px([p, q])
            middle = cam.distort_px([(p + q) / 2])[0]
            chord_middle = ends.mean(axis=0)
            assert np.linalg.norm(middle - centre) > np.linalg.norm(chord_middle - centre) + 1.0
        # the labels do not depend on the lens: the pinhole annotation labels back with K
        label = label_from_annotation(a, cam)
        assert label.heading_deg == pytest.approx(float(r["heading_deg"]), abs=0.05)
        assert label.distance_ratio == pytest.approx(float(r["distance_ratio"]), abs=0.002)
