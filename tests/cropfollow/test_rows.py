"""Ground truthing: round trips through the forward model, noise, and bad annotations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cropfollow.annotation_synth import roundtrip_study
from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import (
    Annotation,
    AnnotationError,
    annotation_from_pose,
    label_from_annotation,
    roll_from_horizon,
)

CAMERA = Camera.default()  # fx ≠ fy: the resized 320x240 frames
# The same sensor cropped to 4:3 before resizing: square pixels, a narrower view.
SQUARE = Camera(342.69, 342.69, 407.9, 221.8, 832, 468).cropped(104, 0, 624, 468).resized(320, 240)
HEADING_TOL_DEG = 0.05  # noise-free round trip: float arithmetic only, far below a label's worth
RATIO_TOL = 0.002  # the same, in the ratio d


def _check(camera: Camera, pose: CameraPose, width_m: float, d: float, horizon: bool) -> None:
    ann = annotation_from_pose(camera, pose, width_m, d, horizon_visible=horizon)
    if horizon:
        assert ann.horizon is not None
        ann = Annotation(ann.image, ann.image_size, ann.left_row, ann.right_row, ann.horizon, ())
    else:
        assert ann.horizon is None and len(ann.stalks) >= 2
    # Through the JSON form, as the CLI reads it.
    label = label_from_annotation(ann.to_dict(), camera)
    assert label.heading_deg == pytest.approx(pose.yaw_deg, abs=HEADING_TOL_DEG)
    assert label.distance_ratio == pytest.approx(d, abs=RATIO_TOL)
    assert label.roll_deg == pytest.approx(pose.roll_deg, abs=HEADING_TOL_DEG)
    assert label.pitch_deg == pytest.approx(pose.pitch_deg, abs=HEADING_TOL_DEG)


@pytest.mark.parametrize("horizon", [True, False], ids=["horizon", "stalks"])
@pytest.mark.parametrize(
    ("camera", "min_share"), [(CAMERA, 0.95), (SQUARE, 0.85)], ids=["resized", "square"]
)
def test_round_trip_at_the_corners_of_the_ranges(
    camera: Camera, min_share: float, horizon: bool
) -> None:
    checked = 0
    corners = list(
        itertools.product(
            (-10.0, 10.0), (0.0, 30.0), (-35.0, 35.0), (0.1, 0.9), (0.5, 1.0), (0.2, 0.6)
        )
    )
    for roll, pitch, yaw, d, width, height in corners:
        pose = CameraPose(height, roll, pitch, yaw)
        try:
            annotation_from_pose(camera, pose, width, d, horizon_visible=horizon)
        except ValueError:
            continue  # e.g. looking 35° away from a row 0.9 lanes off: it is out of view
        _check(camera, pose, width, d, horizon)
        checked += 1
    assert checked >= min_share * len(corners)  # the rest show a row out of view


@pytest.mark.parametrize("horizon", [True, False], ids=["horizon", "stalks"])
def test_round_trip_at_random_poses(horizon: bool) -> None:
    rng = np.random.default_rng(42)
    for _ in range(300):
        pose = CameraPose(
            rng.uniform(0.2, 0.6), rng.uniform(-10, 10), rng.uniform(0, 30), rng.uniform(-35, 35)
        )
        _check(CAMERA, pose, rng.uniform(0.5, 1.0), rng.uniform(0.1, 0.9), horizon)


def test_level_camera_stalks_are_parallel_and_still_work() -> None:
    # Pitch 0: vertical stalks are parallel in the image, their vanishing point at infinity.
    _check(CAMERA, CameraPose(0.35, 4.0, 0.0, 12.0), 0.76, 0.4, horizon=False)


def test_forward_model_lines_are_projections_of_the_scene() -> None:
    # Checks the forward model against plain projection of 3D points, independently of rows.py.
    pose = CameraPose(0.3, 6.0, 12.0, -18.0)
    d_left, d_right = 0.3, 0.46
    ann = annotation_from_pose(CAMERA, pose, d_left + d_right, d_left / (d_left + d_right))

    def distance_to_line(segment, point) -> float:
        (x1, y1), (x2, y2) = segment
        return abs((x2 - x1) * (point[1] - y1) - (y2 - y1) * (point[0] - x1)) / math.hypot(
            x2 - x1, y2 - y1
        )

    for segment, y in ((ann.left_row, d_left), (ann.right_row, -d_right)):
        for x in (1.0, 3.0, 30.0):
            px = CAMERA.project(pose.to_camera([[x, y, 0.0]]))[0]
            assert distance_to_line(segment, px) < 1e-6
    for bearing in (-0.5, 0.0, 0.4):  # far ground points lie on the horizon
        px = CAMERA.project(
            pose.to_camera([[1e7 * math.cos(bearing), 1e7 * math.sin(bearing), 0]])
        )[0]
        assert distance_to_line(ann.horizon, px) < 1e-3
    assert ann.stalks and all(CAMERA.contains(np.asarray(s)).all() for s in ann.stalks)


def test_roll_from_horizon_corrects_the_papers_slope_formula() -> None:
    # The horizon's normalised slope is −tan α; the paper's α = −atan(1/h') would give ~85°.
    alpha = math.radians(5.0)
    pose = CameraPose(0.3, 5.0, 10.0, 0.0)
    ann = annotation_from_pose(CAMERA, pose, 0.76, 0.5)
    (x1, y1), (x2, y2) = ann.horizon
    slope_px = (y2 - y1) / (x2 - x1)
    assert -math.atan(slope_px * CAMERA.fx / CAMERA.fy) == pytest.approx(alpha, abs=1e-9)
    assert abs(-math.atan(1.0 / slope_px) - alpha) > 1.0
    from cropfollow.camera import line_through

    assert roll_from_horizon(line_through(*ann.horizon), CAMERA) == pytest.approx(alpha, abs=1e-9)


def test_labels_depend_on_the_camera() -> None:
    # The same lines read with square-pixel intrinsics give a visibly wrong roll and ratio.
    ann = annotation_from_pose(CAMERA, CameraPose(0.3, 8.0, 15.0, 25.0), 0.76, 0.3)
    wrong = Camera(CAMERA.fx, CAMERA.fx, CAMERA.cx, CAMERA.cy, 320, 240)
    label = label_from_annotation(ann, wrong)
    assert abs(label.roll_deg - 8.0) > 1.0 or abs(label.heading_deg - 25.0) > 1.0


@pytest.mark.parametrize("mode", ["horizon", "stalks"])
def test_one_pixel_noise_gives_small_errors(mode) -> None:
    # Measured (gt check, 500 per mode): p95 heading ≈ 0.7°, d ≈ 0.013 (horizon) / 0.017.
    r = roundtrip_study(CAMERA, 200, 1.0, seed=7, mode=mode)
    assert r.rejected == 0
    assert r.heading_deg.p95 < 1.0
    assert r.distance_ratio.p95 < 0.025
    assert r.roll_deg.p95 < 1.2
    assert r.pitch_deg.p95 < 1.2
    assert r.heading_deg.median > 0.01  # the noise was really applied


def _good() -> dict:
    return annotation_from_pose(CAMERA, CameraPose(0.3, 3.0, 12.0, 8.0), 0.76, 0.45).to_dict()


def _raises(data: dict, match: str) -> None:
    with pytest.raises(AnnotationError, match=match):
        label_from_annotation(data, CAMERA)


def test_bad_annotations_raise_clear_errors() -> None:
    data = _good()
    del data["left_row"]
    _raises(data, "missing key.*'left_row'")

    data = _good()
    data["horizn"] = data["horizon"]
    _raises(data, "unknown key.*'horizn'")

    data = _good()
    data["right_row"] = [[100.0, 50.0], [100.0, 50.0]]
    _raises(data, "'right_row'.*coincide")

    data = _good()
    data["left_row"] = [[10.0, 230.0], [400.0, 20.0]]
    _raises(data, "'left_row' point \\(400, 20\\) lies outside image_size 320x240")

    data = _good()
    data["horizon"] = None
    data["stalks"] = data["stalks"][:1]
    _raises(data, "horizon is null and only 1 stalk")

    data = _good()  # both rows drawn parallel: no vanishing point
    data["left_row"] = [[40.0, 239.0], [140.0, 100.0]]
    data["right_row"] = [[140.0, 239.0], [240.0, 100.0]]
    _raises(data, "parallel")

    data = _good()  # horizon drawn well above where the rows meet
    data["horizon"] = [[-0.5, 5.0], [319.5, 5.0]]
    _raises(data, "vanishing point lies .* below the")

    data = _good()  # horizon drawn well below where the rows meet
    data["horizon"] = [[-0.5, 200.0], [319.5, 200.0]]
    _raises(data, "vanishing point lies .* above the")

    data = _good()
    data["left_row"], data["right_row"] = data["right_row"], data["left_row"]
    _raises(data, "wrong side of the camera centre")

    data = _good()
    data["image_size"] = [640, 480]
    _raises(data, "does not match the camera's 320x240")

    data = _good()
    data["left_row"] = [[1, 2, 3], [4, 5]]
    _raises(data, "'left_row' must be a line")

    with pytest.raises(AnnotationError, match="JSON object"):
        label_from_annotation([1, 2], CAMERA)  # type: ignore[arg-type]


def test_stalks_that_are_not_vertical_are_refused() -> None:
    data = _good()
    data["horizon"] = None
    # Two "stalks" drawn along the ground instead of up the plants.
    data["stalks"] = [data["left_row"], data["right_row"]]
    with pytest.raises(AnnotationError):
        label_from_annotation(data, CAMERA)


def test_an_annotation_on_a_lens_recorded_image_labels_after_undistortion() -> None:
    from cropfollow.rows import Annotation, undistort_annotation

    lens = Camera(fx=300.0, fy=300.0, cx=320.0, cy=240.0, width=640, height=480, k1=-0.2, k2=0.05)
    pose = CameraPose(0.4, 1.5, 8.0, -9.0)
    pin = annotation_from_pose(lens, pose, 0.76, 0.42)  # pinhole lines of this K

    def recorded(seg):
        (a, b) = lens.distort_px([seg[0], seg[1]])
        return (tuple(a), tuple(b))

    # what a person draws on the recorded frame: the same points where the lens put them
    drawn = Annotation(
        image=pin.image,
        image_size=pin.image_size,
        left_row=recorded(pin.left_row),
        right_row=recorded(pin.right_row),
        horizon=None if pin.horizon is None else recorded(pin.horizon),
    )
    label = label_from_annotation(undistort_annotation(drawn, lens), lens)
    assert label.heading_deg == pytest.approx(-9.0, abs=1e-3)
    assert label.distance_ratio == pytest.approx(0.42, abs=1e-4)
    # taken as pinhole lines, the drawn points give another label (or are refused)
    try:
        wrong = label_from_annotation(drawn, lens)
        assert abs(wrong.distance_ratio - 0.42) > 1e-3 or abs(wrong.heading_deg + 9.0) > 0.05
    except ValueError:
        pass
    no_lens = Camera(fx=300.0, fy=300.0, cx=320.0, cy=240.0, width=640, height=480)
    assert undistort_annotation(pin, no_lens) is pin
