"""A real robot's process from its config: the OpenCV camera on a video file the test
writes, the config's validation, and `cropfollow agent run` end to end with the dry-run
drive (the shipped model package perceives the frames)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from robot_agent.adapters import AdapterContext, AdapterError, load_adapter
from robot_agent.adapters.opencv_camera import OpenCvCamera
from robot_agent.hardware import Camera, MonotonicClock
from robot_agent.records import CameraRecord, ControlLogRecord, PerceptionRecord, RunMeta
from robot_agent.robot_config import RobotConfigError, load_robot_config
from robot_agent.run_log import read_log
from tests.robot_agent.robot_files import KEY, PACKAGE, write_video


def test_the_opencv_camera_plays_a_video_file_at_the_model_input(tmp_path) -> None:
    cam = OpenCvCamera(str(write_video(tmp_path / "v.avi", 12)), 320, 240, fps=200.0)
    assert isinstance(cam, Camera)
    frames = []
    deadline = time.monotonic() + 10
    while not cam.ended.is_set() or cam.frames_grabbed > len(frames):
        f = cam.read()
        if f is not None:
            frames.append(f)
        elif time.monotonic() > deadline:
            break
        else:
            time.sleep(0.001)
    cam.close()
    assert frames and all(
        f.image.shape == (240, 320, 3) and f.image.dtype == np.uint8 for f in frames
    )
    seqs, stamps = [f.seq for f in frames], [f.stamp_s for f in frames]
    assert seqs == sorted(set(seqs)) and stamps == sorted(stamps)  # in order, each once
    assert cam.frames_grabbed == 12 and cam.read() is None  # the file ended: silent
    assert abs(stamps[-1] - time.monotonic()) < 30  # monotonic clock stamps


def test_a_missing_source_is_refused_with_what_to_give(tmp_path) -> None:
    with pytest.raises(ValueError, match="no such video file"):
        OpenCvCamera(str(tmp_path / "none.avi"), 320, 240)
    ctx = AdapterContext(MonotonicClock(), 320, 240, tmp_path)
    with pytest.raises(AdapterError, match=r"\[camera\].*needs source"):
        load_adapter("camera", "opencv", {}, ctx)
    with pytest.raises(AdapterError, match=r"\[drive\] adapter = 'can-bus' is not known"):
        load_adapter("drive", "can-bus", {}, ctx)
    with pytest.raises(AdapterError, match="is not installed"):
        load_adapter("drive", "vendor_motor_driver:make", {}, ctx)


def _config(tmp_path: Path, extra: str = "", video: str = "run.avi") -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(
        f"""
[robot]
name = "test-robot"
log_dir = "logs"

[model]
package = "{PACKAGE}"
trusted_keys = ["{KEY}"]
threads = 1

[camera]
adapter = "opencv"
source = "{video}"

[drive]
adapter = "dry-run"
{extra}
"""
    )
    return path


def test_the_config_names_the_bad_key(tmp_path) -> None:
    with pytest.raises(
        RobotConfigError,
        match=r"\[limits\] cruise_speed: unknown key \(did you mean 'cruise_speed_mps'",
    ):
        load_robot_config(_config(tmp_path, "[limits]\ncruise_speed = 0.5\n"))
    with pytest.raises(
        RobotConfigError, match=r"\[limits\] cruise_speed_mps: .*less than or equal to 1.6"
    ):
        load_robot_config(_config(tmp_path, "[limits]\ncruise_speed_mps = 5.0\n"))
    with pytest.raises(RobotConfigError, match=r"\[fleet\] server: .*http://"):
        load_robot_config(
            _config(tmp_path, '[fleet]\nserver = "fleet.example"\nrobot_id = 1\nkey_file = "k"\n')
        )
    bad = _config(tmp_path).read_text().replace('[drive]\nadapter = "dry-run"\n', "")
    (tmp_path / "robot.toml").write_text(bad)
    with pytest.raises(RobotConfigError, match=r"\[drive\]: required, missing"):
        load_robot_config(tmp_path / "robot.toml")


def test_agent_run_drives_a_video_file_camera_and_logs_the_run(tmp_path, capsys) -> None:
    from cropfollow_tools.cli import main

    write_video(tmp_path / "run.avi", 60, (320, 240))  # 3 s at 20 FPS
    assert main(["agent", "run", "--config", str(_config(tmp_path)), "--duration", "1.5"]) == 0
    out = capsys.readouterr().out
    assert "dry run: the drive adapter commands nothing" in out
    (log,) = (tmp_path / "logs").glob("test-robot-*.mcap")
    msgs = read_log(log)
    meta = msgs[0][1]
    assert isinstance(meta, RunMeta) and meta.robot == "test-robot"
    assert "frames perceived" in out
    perceived = [m for _, m in msgs if isinstance(m, PerceptionRecord)]
    assert len(perceived) >= 5 and all(m.source.startswith("model ") for m in perceived)
    assert all(m.heading_deg is not None for m in perceived)
    assert any(isinstance(m, CameraRecord) for _, m in msgs)  # the first frame is kept
    controls = [m for _, m in msgs if isinstance(m, ControlLogRecord)]
    # no encoders, no gyro: safety stops the robot within its timeout, and says why
    assert controls[-1].speed_mps == 0.0 and controls[-1].safety == "stop"
    assert any("encoders silent" in r for r in controls[-1].reasons)


def test_the_camera_mount_gives_the_keypoint_geometry(tmp_path) -> None:
    from cropfollow.camera import Camera

    Camera.default().save(tmp_path / "camera.json")
    cfg = load_robot_config(_config(tmp_path))
    assert cfg.geometry() is None  # no calibration, no mount: regression models only
    text = (
        _config(tmp_path)
        .read_text()
        .replace("[camera]\n", '[camera]\ncalibration = "camera.json"\nmount_pitch_deg = 8.5\n')
    )
    (tmp_path / "robot.toml").write_text(text)
    cfg = load_robot_config(tmp_path / "robot.toml")
    g = cfg.geometry()
    assert g is not None and (g.roll_deg, g.pitch_deg) == (0.0, 8.5)
    assert g.camera == Camera.default()
    assert "mount_pitch_deg" not in cfg.camera.options()  # not passed to the camera adapter
    (tmp_path / "robot.toml").write_text(text.replace("8.5", "80"))
    with pytest.raises(RobotConfigError, match=r"\[camera\] mount_pitch_deg"):
        load_robot_config(tmp_path / "robot.toml")
