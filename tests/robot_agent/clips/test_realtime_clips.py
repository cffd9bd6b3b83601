"""Clips on the real robot's path (robot_agent.robot.drive_realtime on threads and the wall
clock, an OpenCV camera on a video file, the clip writer's thread): a model that says it
does not know latches safety's "help", which makes a clip, joined by the σ trigger before
it and a person's capture; and the robot process keeps clips from its [clips] config."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from robot_agent.adapters.dry_run import DryRunDrive, NoSensor
from robot_agent.adapters.opencv_camera import OpenCvCamera
from robot_agent.agent import AgentConfig, Hardware
from robot_agent.clips.clipfile import read_clip
from robot_agent.clips.keeper import ClipKeeper
from robot_agent.hardware import CameraFrame, MonotonicClock
from robot_agent.records import Observation
from robot_agent.robot import drive_realtime
from robot_agent.robot_config import RobotConfigError, load_robot_config
from tests.robot_agent.robot_files import KEY, PACKAGE, write_video
from tests.waiting import until


def _unsure(frame: CameraFrame) -> Observation:
    """A model that sees the row but says it does not know (σ_φ 20°, beyond safety's 8°)."""
    return Observation(0.0, 0.5, 20.0, 0.3, frame.stamp_s, "model unsure-1")


def test_a_help_latch_on_the_real_time_path_makes_a_clip(tmp_path: Path) -> None:
    video = write_video(tmp_path / "row.avi", 200, (320, 240))
    camera = OpenCvCamera(str(video), 320, 240, fps=20.0, loop=True)
    clock = MonotonicClock()
    hw = Hardware(camera, NoSensor(), NoSensor(), DryRunDrive(), clock)
    keeper = ClipKeeper(
        tmp_path / "clips",
        robot_id=3,
        intrinsics=None,
        model_version=lambda: "unsure-1",
        on_event=lambda *a: None,
        background=True,
    )
    acks: list[tuple[bool, str]] = []

    def capture_soon() -> None:
        until(lambda: keeper.tap.frames_kept > 10, timeout_s=20.0, what="frames in the ring")
        acks.append(keeper.tap.request_capture())

    asking = threading.Thread(target=capture_soon, daemon=True)
    asking.start()
    try:
        run = drive_realtime(
            hw, _unsure, AgentConfig(use_imu=False), duration_s=3.5, clips=keeper.tap
        )
    finally:
        camera.close()
        asking.join(20.0)
        keeper.close()
    assert run.agent.safety.state == "help"
    assert acks and acks[0][0]
    (entry,) = keeper.store.entries()
    meta, jpegs = read_clip(keeper.store.path(entry.sha256))
    kinds = [t.trigger for t in meta.triggers]
    assert meta.trigger == "help_request" and meta.intervention_cause == "safety_help"
    assert kinds[0] == "high_sigma" and set(kinds) == {"high_sigma", "capture", "help_request"}
    assert "perception unhealthy" in next(
        t.detail for t in meta.triggers if t.trigger == "help_request"
    )
    stamps = [f.stamp_s for f in meta.frames]
    assert stamps == sorted(stamps) and len(stamps) >= 20
    assert abs(stamps[-1] - time.monotonic()) < 60  # the robot's monotonic clock
    assert sum(f.perception is not None for f in meta.frames) >= 0.8 * len(stamps)
    img = cv2.imdecode(np.frombuffer(jpegs[-1], np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (240, 320, 3)


def _config(tmp_path: Path, clips: str) -> Path:
    write_video(tmp_path / "run.avi", 60, (320, 240))
    path = tmp_path / "robot.toml"
    path.write_text(
        f"""
[robot]
name = "test-robot"
[model]
package = "{PACKAGE}"
trusted_keys = ["{KEY}"]
threads = 1
[camera]
adapter = "opencv"
source = "run.avi"
[drive]
adapter = "dry-run"
{clips}
"""
    )
    return path


def test_the_clips_config_is_read_and_checked(tmp_path: Path) -> None:
    cfg = load_robot_config(_config(tmp_path, '[clips]\nfolder = "kept"\nquota_mib = 2.5\n'))
    assert cfg.clips is not None and cfg.clips.enabled and cfg.clips.quota_bytes == int(2.5 * 2**20)
    assert cfg.resolve(cfg.clips.folder) == tmp_path / "kept"
    assert load_robot_config(_config(tmp_path, "")).clips is None  # no [clips]: none kept
    with pytest.raises(
        RobotConfigError, match=r"\[clips\] quota: unknown key \(did you mean 'quota_mib'"
    ):
        load_robot_config(_config(tmp_path, "[clips]\nquota = 5\n"))
    with pytest.raises(RobotConfigError, match=r"\[clips\] quota_mib: .*greater than 0"):
        load_robot_config(_config(tmp_path, "[clips]\nquota_mib = 0\n"))


def test_the_robot_process_keeps_clips_from_its_config(tmp_path: Path, capsys) -> None:
    from cropfollow_tools.cli import main

    path = _config(tmp_path, '[clips]\nfolder = "kept"\nquota_mib = 64\n')
    assert main(["agent", "run", "--config", str(path), "--duration", "1.0"]) == 0
    out = capsys.readouterr().out
    assert f"clips: {tmp_path / 'kept'} (0 kept, 0.0 of 64 MiB)" in out
    assert (tmp_path / "kept" / "index.json").is_file()
    off = _config(tmp_path, '[clips]\nfolder = "off"\nenabled = false\n')
    assert main(["agent", "run", "--config", str(off), "--duration", "0.5"]) == 0
    assert "clips:" not in capsys.readouterr().out and not (tmp_path / "off").exists()
