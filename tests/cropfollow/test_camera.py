"""Camera intrinsics, files, projection and homographies."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from cropfollow.camera import (
    Camera,
    CameraError,
    CameraPose,
    camera_from_label_row,
    line_through,
    rotation_homography,
    rotation_x,
    rotation_y,
    rotation_z,
    warp_image,
    warp_line,
    warp_points,
)


def test_default_camera_is_the_ov2710_calibration_resized_to_320x240() -> None:
    cam = Camera.default()
    assert (cam.width, cam.height) == (320, 240)
    assert cam.fx == pytest.approx(342.69 * 320 / 832)
    assert cam.fy == pytest.approx(342.69 * 240 / 468)
    assert cam.cx == pytest.approx((407.9 + 0.5) * 320 / 832 - 0.5)
    assert cam.cy == pytest.approx((221.8 + 0.5) * 240 / 468 - 0.5)
    # Resizing keeps the field of view: the same ray hits the same relative image position.
    native = Camera(342.69, 342.69, 407.9, 221.8, 832, 468)
    ray = np.array([[0.3, -0.2, 1.0]])
    a = native.project(ray)[0]
    b = cam.project(ray)[0]
    assert (b[0] + 0.5) / 320 == pytest.approx((a[0] + 0.5) / 832)
    assert (b[1] + 0.5) / 240 == pytest.approx((a[1] + 0.5) / 468)


def test_json_round_trip(tmp_path) -> None:
    cam = Camera(300.0, 310.0, 160.2, 119.7, 320, 240)
    path = tmp_path / "cam.json"
    cam.save(path)
    assert Camera.load(path) == cam


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 320}, "missing height"),
        ({"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 320, "height": 240, "k4": 0}, "unknown key"),
        (
            {"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 320, "height": 240, "k2": "0.1"},
            "k2 must be a number",
        ),
        (
            {"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 320, "height": 240, "p1": True},
            "p1 must be a number",
        ),
        (
            {"fx": -1, "fy": 1, "cx": 1, "cy": 1, "width": 320, "height": 240},
            "fx must be a positive",
        ),
        (
            {"fx": "a", "fy": 1, "cx": 1, "cy": 1, "width": 320, "height": 240},
            "fx must be a number",
        ),
        (
            {"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 32.5, "height": 240},
            "width must be a positive whole",
        ),
    ],
)
def test_bad_camera_files_are_refused_with_the_key_named(tmp_path, data, message) -> None:
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CameraError, match=message):
        Camera.load(path)


def test_missing_or_broken_camera_file(tmp_path) -> None:
    with pytest.raises(CameraError, match="cannot read camera file"):
        Camera.load(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{fx: 1")
    with pytest.raises(CameraError, match="not valid JSON"):
        Camera.load(tmp_path / "bad.json")


def test_project_and_back_project_round_trip_with_non_square_pixels() -> None:
    cam = Camera(131.8, 175.7, 156.6, 113.5, 320, 240)
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-1, 1, 50), rng.uniform(0.5, 9, 50)])
    px = cam.project(pts)
    np.testing.assert_allclose(cam.back_project(px, pts[:, 2]), pts, atol=1e-12)
    assert np.all(np.isnan(cam.project([[0.0, 0.0, -1.0]])))


def test_pose_conventions_match_design() -> None:
    cam = Camera.default()
    far_ahead = [[1.0e4, 0.0, 1.6]]  # a point far along the row at about camera height
    # Heading φ > 0 (turned left): the row's vanishing point lies right of centre.
    px = cam.project(CameraPose(0.4, yaw_deg=10.0).to_camera(far_ahead))[0]
    assert px[0] > cam.cx + 20
    assert math.degrees(math.atan((px[0] - cam.cx) / cam.fx)) == pytest.approx(10.0, abs=1e-3)
    # Pitch down: the horizon is above the principal point.
    px = cam.project(CameraPose(0.4, pitch_deg=10.0).to_camera([[1.0e6, 0.0, 0.4]]))[0]
    assert px[1] == pytest.approx(cam.cy - cam.fy * math.tan(math.radians(10.0)), abs=1e-3)
    # Roll > 0 (right side down): the horizon rises to the right.
    pose = CameraPose(0.4, roll_deg=5.0)
    left_far, right_far = cam.project(pose.to_camera([[1e6, 3e5, 0.4], [1e6, -3e5, 0.4]]))
    assert right_far[1] < left_far[1]
    # The left row (y > 0 in the row frame) appears left of the right row.
    near_left, near_right = cam.project(
        CameraPose(0.4, pitch_deg=15).to_camera([[2, 0.3, 0], [2, -0.4, 0]])
    )
    assert near_left[0] < cam.cx < near_right[0]
    # Gravity in the camera frame: (sin α cos θ, cos α cos θ, sin θ).
    a, t = math.radians(7.0), math.radians(20.0)
    np.testing.assert_allclose(
        CameraPose(0.4, 7.0, 20.0, 13.0).down_in_camera(),
        [math.sin(a) * math.cos(t), math.cos(a) * math.cos(t), math.sin(t)],
        atol=1e-12,
    )


def test_rotation_homography_maps_rays_like_the_rotation() -> None:
    cam = Camera(131.8, 175.7, 156.6, 113.5, 320, 240)
    rot = rotation_z(0.1) @ rotation_x(-0.3) @ rotation_y(0.2)
    rays = np.array([[0.1, 0.2, 1.0], [-0.4, 0.1, 1.0], [0.3, -0.3, 1.0]])
    before = cam.project(rays)
    after = cam.project(rays @ rot.T)
    np.testing.assert_allclose(warp_points(rotation_homography(cam, rot), before), after, atol=1e-9)


def test_warp_line_keeps_points_on_lines() -> None:
    cam = Camera.default()
    h = rotation_homography(cam, rotation_z(0.2) @ rotation_x(0.1))
    p, q = np.array([10.0, 200.0]), np.array([250.0, 40.0])
    line = warp_line(h, line_through(p, q))
    for point in warp_points(h, [p, q, (p + q) / 2]):
        assert abs(line @ np.array([point[0], point[1], 1.0])) < 1e-9


def test_warp_image_moves_content_like_warp_points() -> None:
    img = np.zeros((60, 80), np.uint8)
    img[20:24, 30:34] = 255
    shift = np.array([[1.0, 0.0, 7.0], [0.0, 1.0, -5.0], [0.0, 0.0, 1.0]])
    out = warp_image(img, shift)
    ys, xs = np.nonzero(out > 128)
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (37, 40, 15, 18)
    rgb = np.dstack([img, img // 2, img // 4])
    assert warp_image(rgb, shift).shape == rgb.shape


# A wide-angle board camera's lens (barrel), as OpenCV's calibration reports one.
WIDE = Camera(200.0, 205.0, 161.3, 118.2, 320, 240, k1=-0.3, k2=0.08, p1=1e-3, p2=-7e-4)


def _frame_grid(cam: Camera, step_px: float = 4.0) -> np.ndarray:
    """Pixels over the whole image area, edges and corners included."""
    xs = np.append(np.arange(-0.5, cam.width - 0.5, step_px), cam.width - 0.5)
    ys = np.append(np.arange(-0.5, cam.height - 0.5, step_px), cam.height - 0.5)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


@pytest.mark.parametrize("k1", [-0.35, -0.25, -0.1, -0.02, 0.05, 0.1])
def test_undistort_inverts_distort_over_the_frame(k1: float) -> None:
    cam = Camera(190.0, 190.0, 160.0, 119.5, 320, 240, k1=k1, k2=0.35 * abs(k1), p1=5e-4, p2=-5e-4)
    recorded = _frame_grid(cam)  # every recorded pixel: where does its ray come from?
    pinhole = cam.undistort_px(recorded)
    assert np.isfinite(pinhole).all()
    np.testing.assert_allclose(cam.distort_px(pinhole), recorded, atol=0.01)
    # and the other way, from pinhole pixels over the frame
    grid = _frame_grid(cam)
    np.testing.assert_allclose(cam.undistort_px(cam.distort_px(grid)), grid, atol=0.01)


def test_distortion_matches_opencv() -> None:
    grid = _frame_grid(WIDE, 8.0)
    rays = np.column_stack(
        [(grid[:, 0] - WIDE.cx) / WIDE.fx, (grid[:, 1] - WIDE.cy) / WIDE.fy, np.ones(len(grid))]
    )
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), WIDE.K, WIDE.distortion)
    np.testing.assert_allclose(WIDE.distort_px(grid), projected[:, 0], atol=1e-9)
    recorded = WIDE.distort_px(grid)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    opencv = cv2.undistortPoints(
        recorded[:, None, :], WIDE.K, WIDE.distortion, R=np.eye(3), P=WIDE.K, criteria=criteria
    )
    np.testing.assert_allclose(WIDE.undistort_px(recorded), opencv[:, 0], atol=1e-6)
    # barrel: a point off centre is recorded nearer the centre than the pinhole puts it
    corner = np.array([[WIDE.cx + 150.0, WIDE.cy + 110.0]])
    assert np.linalg.norm(WIDE.distort_px(corner) - [WIDE.cx, WIDE.cy]) < 150.0


def test_zero_distortion_is_the_identity() -> None:
    cam = Camera(131.8, 175.7, 156.6, 113.5, 320, 240)
    assert not cam.has_distortion and WIDE.has_distortion
    assert Camera(1.0, 1.0, 0.0, 0.0, 2, 2, p2=1e-6).has_distortion
    grid = _frame_grid(cam, 16.0)
    np.testing.assert_array_equal(cam.distort_px(grid), grid)
    np.testing.assert_allclose(cam.undistort_px(grid), grid, atol=1e-12)
    np.testing.assert_array_equal(cam.distortion, np.zeros(5))


def test_undistort_beyond_the_fold_is_nan() -> None:
    # k1 < 0 alone folds back at r = 1/sqrt(3|k1|): the recorded radius peaks there
    cam = Camera(100.0, 100.0, 0.0, 0.0, 640, 480, k1=-0.3)
    r_fold = 1.0 / math.sqrt(0.9)
    r_max = r_fold * (1.0 - 0.3 * r_fold**2)
    out = cam.undistort_px([[100.0 * 0.9 * r_max, 0.0], [100.0 * 1.1 * r_max, 0.0]])
    assert np.isfinite(out[0]).all() and np.isnan(out[1]).all()
    assert out[0, 0] < 100.0 * r_fold


def test_pinhole_camera_file_is_unchanged_and_distortion_round_trips(tmp_path) -> None:
    cam = Camera(300.0, 310.0, 160.2, 119.7, 320, 240)
    assert list(cam.to_dict()) == ["fx", "fy", "cx", "cy", "width", "height"]
    cam.save(tmp_path / "pinhole.json")
    assert (tmp_path / "pinhole.json").read_text() == (
        '{\n  "fx": 300.0,\n  "fy": 310.0,\n  "cx": 160.2,\n  "cy": 119.7,\n'
        '  "width": 320,\n  "height": 240\n}\n'
    )
    WIDE.save(tmp_path / "wide.json")
    data = json.loads((tmp_path / "wide.json").read_text())
    assert (data["k1"], data["k2"], data["p1"], data["p2"], data["k3"]) == (
        -0.3,
        0.08,
        1e-3,
        -7e-4,
        0.0,
    )
    assert Camera.load(tmp_path / "wide.json") == WIDE
    # integers are numbers too; absent coefficients are zero
    assert Camera.from_dict({**cam.to_dict(), "k1": -1}).k1 == -1.0
    assert Camera.from_dict({**cam.to_dict(), "k2": 0.01}) == replace(cam, k2=0.01)


@pytest.mark.parametrize("key", ["k1", "k2", "p1", "p2", "k3"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_distortion_is_refused_naming_the_key(key: str, value: float) -> None:
    data = {**Camera.default().to_dict(), key: value}
    with pytest.raises(CameraError, match=f"camera {key} must be a finite number"):
        Camera.from_dict(data)
    with pytest.raises(CameraError, match=f"camera {key} must be a finite"):
        Camera(1.0, 1.0, 0.0, 0.0, 2, 2, **{key: value})


def test_resized_and_cropped_keep_the_distortion() -> None:
    half = WIDE.resized(160, 120)
    assert half.distortion.tolist() == WIDE.distortion.tolist()
    # the same ray is recorded at the same relative position after resizing
    ray_px = np.array([[20.0, 15.0], [300.0, 230.0]])
    a = WIDE.distort_px(ray_px)
    b = half.distort_px((ray_px + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose((b + 0.5) * 2.0 - 0.5, a, atol=1e-9)
    crop = WIDE.cropped(10, 20, 200, 150)
    assert crop.distortion.tolist() == WIDE.distortion.tolist()
    offset = np.array([10.0, 20.0])
    np.testing.assert_allclose(crop.distort_px(ray_px - offset) + offset, a, atol=1e-9)


def test_camera_from_label_row() -> None:
    row = {
        "image": "images/r0000_f00000.jpg",
        "camera_fx_px": "250.5",
        "camera_fy_px": "251.0",
        "camera_cx_px": "211.0",
        "camera_cy_px": "119.5",
        "camera_width_px": "424",
        "camera_height_px": "240",
        "camera_k1": "-0.2",
        "camera_k2": "0.05",
        "camera_p1": "0.0004",
        "camera_p2": "-0.0002",
        "camera_k3": "0.000000000",
    }
    assert camera_from_label_row(row) == Camera(
        250.5, 251.0, 211.0, 119.5, 424, 240, k1=-0.2, k2=0.05, p1=4e-4, p2=-2e-4
    )
    assert camera_from_label_row({"image": "a.jpg", "camera_fx_px": ""}) is None
    assert camera_from_label_row({"image": "a.jpg"}) is None
    # a row from before sizes and lenses were written: the default camera's frame, no lens
    intrinsics = {k: v for k, v in row.items() if k.endswith(("fx_px", "fy_px", "cx_px", "cy_px"))}
    assert camera_from_label_row(intrinsics) == Camera(250.5, 251.0, 211.0, 119.5, 320, 240)
    with pytest.raises(CameraError, match="camera_p1 must be a number"):
        camera_from_label_row({**row, "camera_p1": "x"})
    with pytest.raises(CameraError, match="camera height must be a positive whole"):
        camera_from_label_row({**row, "camera_height_px": "0"})
