"""Keypoints ↔ φ, d: synthetic projections round-trip through the decoding, σ propagates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cropfollow.camera import Camera, CameraPose
from cropfollow.keypoints import (
    KeypointError,
    bottom_row_y,
    decode,
    decode_with_sigma,
    down_from_attitude,
    keypoints_from_annotation,
    mirror_keypoints,
    scale_keypoints,
)
from cropfollow.rows import annotation_from_pose, label_from_annotation


def _poses(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (
            CameraPose(
                float(rng.uniform(0.2, 0.6)),
                float(rng.uniform(-6, 6)),
                float(rng.uniform(-5, 15)),
                float(rng.uniform(-30, 30)),
            ),
            float(rng.uniform(0.5, 1.0)),
            float(rng.uniform(0.15, 0.85)),
        )


@pytest.mark.parametrize(
    "camera",
    [Camera.default(), Camera(fx=110.0, fy=110.0, cx=212.0, cy=120.0, width=424, height=240)],
)
def test_keypoints_of_a_projected_pose_decode_to_its_label(camera: Camera) -> None:
    checked = 0
    for pose, lane_m, d in _poses(60):
        try:
            ann = annotation_from_pose(camera, pose, lane_m, d)
        except ValueError:
            continue  # a row out of view from this pose
        kp = keypoints_from_annotation(ann, camera)
        assert kp[3] == pytest.approx(bottom_row_y(camera))
        assert kp[5] == pytest.approx(bottom_row_y(camera))
        got = decode(kp, camera, down_from_attitude(pose.roll_deg, pose.pitch_deg))
        # the label the paper's steps give on the same annotation, and the pose itself
        label = label_from_annotation(ann, camera)
        assert got.heading_deg == pytest.approx(label.heading_deg, abs=1e-6)
        assert got.distance_ratio == pytest.approx(label.distance_ratio, abs=1e-6)
        assert got.heading_deg == pytest.approx(pose.yaw_deg, abs=1e-6) or got.heading_deg == (
            pytest.approx(-pose.yaw_deg, abs=1e-6)
        )
        assert got.distance_ratio == pytest.approx(d, abs=1e-6)
        checked += 1
    assert checked > 30


def test_a_wrong_attitude_gives_a_wrong_decoding() -> None:
    # the geometry needs the robot's own attitude: 10° of pitch error moves d by several
    # hundredths, a roll error moves φ
    cam = Camera.default()
    pose = CameraPose(0.32, 3.0, 10.0, 12.0)
    kp = keypoints_from_annotation(annotation_from_pose(cam, pose, 0.76, 0.4), cam)
    right = decode(kp, cam, down_from_attitude(3.0, 10.0))
    wrong = decode(kp, cam, down_from_attitude(3.0, 0.0))
    assert right.distance_ratio == pytest.approx(0.4, abs=1e-6)
    assert abs(wrong.distance_ratio - right.distance_ratio) > 0.02
    rolled = decode(kp, cam, down_from_attitude(-7.0, 10.0))
    assert abs(rolled.heading_deg - right.heading_deg) > 1.0


def test_sigma_propagates_and_grows_with_keypoint_sigma() -> None:
    cam = Camera.default()
    pose = CameraPose(0.32, 0.0, 10.0, 5.0)
    kp = keypoints_from_annotation(annotation_from_pose(cam, pose, 0.76, 0.5), cam)
    down = down_from_attitude(0.0, 10.0)
    small = decode_with_sigma(kp, np.full(6, 1.0), cam, down)
    large = decode_with_sigma(kp, np.full(6, 3.0), cam, down)
    assert 0 < small.heading_sigma_deg < large.heading_sigma_deg
    assert large.heading_sigma_deg == pytest.approx(3 * small.heading_sigma_deg, rel=1e-6)
    # Monte Carlo: σ of the decoded φ under independent keypoint noise matches the propagation
    rng = np.random.default_rng(1)
    samples = [decode(kp + rng.normal(0, 1.0, 6), cam, down).heading_deg for _ in range(400)]
    assert np.std(samples) == pytest.approx(small.heading_sigma_deg, rel=0.15)
    # the vanishing point's x alone moves φ; a bottom point's y does not move d at all
    only_vp_y = decode_with_sigma(kp, [0, 1, 0, 0, 0, 0], cam, down)
    assert only_vp_y.heading_sigma_deg < 0.05 * small.heading_sigma_deg + 1e-9


def test_mirrored_keypoints_decode_to_the_mirrored_label() -> None:
    cam = Camera(fx=150.0, fy=150.0, cx=159.5, cy=119.5, width=320, height=240)
    pose = CameraPose(0.32, 0.0, 10.0, 8.0)
    kp = keypoints_from_annotation(annotation_from_pose(cam, pose, 0.76, 0.3), cam)
    down = down_from_attitude(0.0, 10.0)
    a = decode(kp, cam, down)
    b = decode(mirror_keypoints(kp, cam.width), cam, down)
    assert b.heading_deg == pytest.approx(-a.heading_deg, abs=1e-6)
    assert b.distance_ratio == pytest.approx(1 - a.distance_ratio, abs=1e-6)


def test_scaled_keypoints_decode_the_same_with_the_resized_camera() -> None:
    cam = Camera.default()
    pose = CameraPose(0.4, 2.0, 6.0, -10.0)
    kp = keypoints_from_annotation(annotation_from_pose(cam, pose, 0.8, 0.6), cam)
    small = cam.resized(160, 120)
    down = down_from_attitude(2.0, 6.0)
    a = decode(kp, cam, down)
    # the bottom edge of the small image is the bottom edge of the big one, scaled
    b = decode(scale_keypoints(kp, cam, 160, 120), small, down)
    assert b.heading_deg == pytest.approx(a.heading_deg, abs=1e-6)
    assert b.distance_ratio == pytest.approx(a.distance_ratio, abs=1e-6)


def test_keypoints_that_cannot_be_decoded_say_why() -> None:
    cam = Camera.default()
    down = down_from_attitude(0.0, 10.0)
    with pytest.raises(KeypointError, match="finite"):
        decode([math.nan, 0, 0, 0, 0, 0], cam, down)
    with pytest.raises(KeypointError, match="wrong side"):
        # left and right swapped
        decode([160, 80, 300, 239.5, 20, 239.5], cam, down)


def test_the_robot_geometry_decodes_at_input_size_and_reports_blind_on_failure() -> None:
    from cropfollow.keypoints import (
        BLIND_DISTANCE_SIGMA,
        BLIND_HEADING_SIGMA_DEG,
        CameraGeometry,
    )

    cam = Camera.default()  # calibration at 320x240; the network sees 160x120
    pose = CameraPose(0.32, 0.0, 10.0, 6.0)
    kp = keypoints_from_annotation(annotation_from_pose(cam, pose, 0.76, 0.45), cam)
    geometry = CameraGeometry(cam, 0.0, 10.0)
    r = geometry.decode(scale_keypoints(kp, cam, 160, 120), np.full(6, 0.5), 160, 120)
    assert r.heading_deg == pytest.approx(6.0, abs=1e-6)
    assert r.distance_ratio == pytest.approx(0.45, abs=1e-6)
    assert 0 < r.heading_sigma_deg < 5
    # the robot's tilt adds to the mount: 5° of pitch the wrong way moves d
    tilted = geometry.decode(scale_keypoints(kp, cam, 160, 120), np.full(6, 0.5), 160, 120, (0, 5))
    assert abs(tilted.distance_ratio - 0.45) > 0.005
    # a robot on a side-hill: the camera is the mount plus the body's roll and pitch; the
    # IMU's tilt given to decode recovers the pose exactly
    hill = CameraPose(0.32, 2.0, 13.0, 6.0)
    kp_hill = scale_keypoints(
        keypoints_from_annotation(annotation_from_pose(cam, hill, 0.76, 0.45), cam), cam, 160, 120
    )
    on_hill = geometry.decode(kp_hill, np.full(6, 0.5), 160, 120, (2.0, 3.0))
    assert on_hill.heading_deg == pytest.approx(6.0, abs=1e-6)
    assert on_hill.distance_ratio == pytest.approx(0.45, abs=1e-6)
    level = geometry.decode(kp_hill, np.full(6, 0.5), 160, 120)
    assert abs(level.distance_ratio - 0.45) > 0.005 or abs(level.heading_deg - 6.0) > 0.3
    blind = geometry.decode([80, 40, 150, 119.5, 10, 119.5], np.ones(6), 160, 120)
    assert (blind.heading_sigma_deg, blind.distance_ratio_sigma) == (
        BLIND_HEADING_SIGMA_DEG,
        BLIND_DISTANCE_SIGMA,
    )
    with pytest.raises(ValueError, match="pitch_deg"):
        CameraGeometry(cam, 0.0, 80.0)


def test_keypoints_of_a_distorted_lens_lie_where_the_lens_puts_the_rows() -> None:
    pin = Camera(fx=160.0, fy=160.0, cx=159.5, cy=119.5, width=320, height=240)
    lens = Camera(fx=160.0, fy=160.0, cx=159.5, cy=119.5, width=320, height=240, k1=-0.25, k2=0.07)
    pose = CameraPose(0.35, 1.0, 9.0, 7.0)
    ann = annotation_from_pose(pin, pose, 0.76, 0.35)  # the annotation is in pinhole pixels
    kp_pin = keypoints_from_annotation(ann, pin)
    kp_lens = keypoints_from_annotation(ann, lens)
    # the bottom points lie on the frame's bottom edge where the lens records the rows: their
    # pinhole sources lie on the annotated (pinhole) row lines
    from cropfollow.camera import line_through

    assert kp_lens[3] == pytest.approx(bottom_row_y(lens), abs=1e-6)
    for seg, (x, y) in ((ann.left_row, kp_lens[2:4]), (ann.right_row, kp_lens[4:6])):
        line = line_through(*seg)
        src = lens.undistort_px([[x, y]])[0]
        assert (
            abs(line @ [src[0], src[1], 1.0]) / np.hypot(*line[:2]) < 0.01
        )  # px: linear steps along the curve
    assert abs(kp_lens[2] - kp_pin[2]) > 0.01 or abs(kp_lens[0] - kp_pin[0]) > 0.5
    down = down_from_attitude(1.0, 9.0)
    got = decode(kp_lens, lens, down)
    assert got.heading_deg == pytest.approx(7.0, abs=1e-3)
    assert got.distance_ratio == pytest.approx(0.35, abs=1e-4)
    # decoded as if there were no lens, the same points are wrong
    wrong = decode(kp_lens, pin, down)
    assert abs(wrong.distance_ratio - 0.35) > 50 * abs(got.distance_ratio - 0.35)
    assert abs(wrong.distance_ratio - 0.35) > 0.003
