"""The simulated world: hardware ports, body and sensors, interventions, LiDAR, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent import hardware as hw
from sim.robot import BODY_WIDTH_M
from sim.scenario import scenario_from_dict
from sim.world import LANE_DEPARTURE, STALK_CONTACT, SimWorld


def _scenario(base: str = "late-straight", **sections):
    data = {"base": base, "rows": {"row_length_m": 30.0}}
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    return scenario_from_dict(data)


def _drive_centred(world: SimWorld, seconds: float, speed: float = 0.6) -> None:
    for _ in range(int(seconds / world.dt_s)):
        _, e, h = world.lane_position()
        world.drive.command(speed, -2.5 * e - 2.0 * h)
        world.step()


def test_ports_implement_the_hardware_protocols() -> None:
    w = SimWorld(_scenario(), lidar=True)
    for port, proto in (
        (w.camera, hw.Camera),
        (w.imu, hw.Imu),
        (w.odometry, hw.Odometry),
        (w.lidar, hw.Lidar),
        (w.drive, hw.Drive),
        (w.clock, hw.Clock),
    ):
        assert isinstance(port, proto)
    frame = w.camera.read()
    assert isinstance(frame, hw.CameraFrame) and frame.image.shape == (240, 320, 3)
    assert w.camera.read() is None  # each frame is delivered once
    w.run_for(0.2)
    later = w.camera.read()
    assert (
        later is not None and later.seq == 3 and later.stamp_s == pytest.approx(3 / 15, abs=0.011)
    )
    assert w.clock.now() == pytest.approx(0.2, abs=1e-9)


def test_careful_driving_has_no_interventions() -> None:
    w = SimWorld(_scenario(), render_frames=False)
    _drive_centred(w, 15.0)
    assert w.interventions == []
    assert w.distance_m == pytest.approx(15.0 * 0.6 * (1 - w.scenario.robot.speed_slip), rel=0.1)


def test_turning_into_the_row_is_a_stalk_contact_and_the_robot_is_put_back() -> None:
    w = SimWorld(_scenario(), render_frames=False)
    for _ in range(int(8.0 / w.dt_s)):
        w.drive.command(0.5, 0.25)
        w.step()
    assert len(w.interventions) >= 2
    first = w.interventions[0]
    assert first.cause == STALK_CONTACT and first.s_m > 0.5 and first.t_s > 0
    assert all(b.s_m >= a.s_m for a, b in zip(w.interventions, w.interventions[1:], strict=False))
    # Right after an intervention the robot stands at the lane centre, aligned.
    w2 = SimWorld(_scenario(), render_frames=False)
    while not w2.interventions:
        w2.drive.command(0.5, 0.25)
        w2.step()
    s, e, h = w2.lane_position()
    f = w2.field
    centre = 0.5 * (float(f.row_offset(f.left_row, s)) + float(f.row_offset(f.right_row, s)))
    assert e == pytest.approx(centre, abs=0.01) and abs(h) < 0.01 and w2.body.state.speed_mps == 0.0
    # The body touching: a contact is reported before its centre reaches the row.
    assert abs(centre - (first.y_m - 0.0)) < 0.5 * 0.76 + BODY_WIDTH_M


def test_leaving_the_lane_through_a_gap_is_a_lane_departure() -> None:
    sc = _scenario(
        gaps={"long_rate_per_m": 0.5, "long_length_min_m": 20.0, "long_length_max_m": 30.0}
    )
    w = SimWorld(sc, render_frames=False)
    full = SimWorld(_scenario(), render_frames=False)
    assert len(w.field.stalk_xy) < 0.1 * len(
        full.field.stalk_xy
    )  # the gaps took nearly every plant
    for _ in range(int(8.0 / w.dt_s)):
        w.drive.command(0.5, 0.25)
        w.step()
    assert any(i.cause == LANE_DEPARTURE for i in w.interventions)


def test_gyro_and_encoders_have_their_noise_and_slip() -> None:
    sc = _scenario(
        sensors={"gyro_noise_radps": 0.01, "gyro_bias_walk_radps": 0.0, "encoder_noise_mps": 0.02},
        robot={"speed_slip": 0.1},
    )
    w = SimWorld(sc, render_frames=False)
    gyro, true_rate, enc_speed, true_speed = [], [], [], []
    for _ in range(800):
        w.drive.command(0.6, 0.0)
        w.step()
        gyro.append(w.imu.read().yaw_rate_radps)
        true_rate.append(w.body.state.true_yaw_rate_radps)
        enc_speed.append(w.odometry.read().speed_mps)
        true_speed.append(w.body.state.true_speed_mps)
    err = np.asarray(gyro) - np.asarray(true_rate)
    assert np.std(err) == pytest.approx(0.01, rel=0.15)
    # Wheels over-read the body's speed by the slip.
    ratio = np.mean(enc_speed[400:]) / np.mean(true_speed[400:])
    assert ratio == pytest.approx(1 / 0.9, rel=0.02)


def test_the_imu_reports_the_terrain_attitude_the_camera_sees() -> None:
    rough = {"roughness_roll_deg": 4.0, "roughness_pitch_deg": 3.0}
    exact = _scenario(ground=rough, sensors={"attitude_noise_deg": 0.0})
    w = SimWorld(exact, render_frames=False, frame_events=True)
    mount = exact.camera.pitch_deg
    seen = []
    for _ in range(300):
        w.drive.command(0.6, 0.0)
        w.step()
        frame = w.camera.read()
        # at each frame captured now, the IMU's attitude is the camera's, less its mount
        if frame is not None and abs(frame.stamp_s - w.t_s) < 1e-9:
            imu, truth = w.imu.read(), w.truth(annotation=False)
            assert imu.roll_deg == pytest.approx(truth.roll_deg, abs=1e-9)
            assert imu.pitch_deg == pytest.approx(truth.pitch_deg - mount, abs=1e-9)
            seen.append(imu.roll_deg)
    assert len(seen) > 10 and np.std(seen) > 0.5  # the terrain really tilts the robot
    noisy = SimWorld(_scenario(ground=rough), render_frames=False, frame_events=True)
    err = []
    for _ in range(3000):
        noisy.drive.command(0.6, 0.0)
        noisy.step()
        if noisy.camera.read() is not None:
            err.append(noisy.imu.read().roll_deg - noisy.truth(annotation=False).roll_deg)
    assert np.std(err) == pytest.approx(0.3, rel=0.25)  # sensors.attitude_noise_deg default
    # without frames nobody asks for the attitude: a gyro's sample
    blind = SimWorld(exact, render_frames=False)
    blind.step()
    assert blind.imu.read().roll_deg is None


def test_lidar_sees_late_rows_and_misses_early_plants() -> None:
    late = SimWorld(_scenario(), lidar=True, render_frames=False)
    scan = late.scan()
    pts = scan.points_m()
    assert len(scan.ranges_m) == 1081 and scan.angle_increment_rad == pytest.approx(
        math.radians(0.25)
    )
    ahead = pts[(pts[:, 0] > 0.3) & (pts[:, 0] < 3.0)]
    f = late.field
    _, e, _ = late.lane_position()
    rows = (
        f.row_offsets_m[f.left_row] - e,
        f.row_offsets_m[f.right_row] - e,
    )  # in the sensor frame
    # Stalks on both rows return (leaves hanging into the lane return too: that is the clutter
    # that fools a LiDAR late in the season).
    for row in rows:
        assert np.sum(np.abs(ahead[:, 1] - row) < 0.05) >= 5
    early = SimWorld(_scenario("early-straight"), lidar=True, render_frames=False)
    assert np.isfinite(early.scan().ranges_m).sum() < 0.05 * np.isfinite(scan.ranges_m).sum()


def test_same_seed_same_run() -> None:
    def run(seed: int):
        w = SimWorld(_scenario().with_seed(seed), render_frames=True)
        frames = []
        for i in range(60):
            w.drive.command(0.6, 0.3 * math.sin(i / 10))
            w.step()
            f = w.camera.read()
            if f is not None:
                frames.append(f.image)
        st = w.body.state
        return (st.x_m, st.y_m, st.yaw_rad), frames

    a, fa = run(5)
    b, fb = run(5)
    c, _ = run(6)
    assert a == b and all(np.array_equal(x, y) for x, y in zip(fa, fb, strict=True))
    assert a != c
