"""The real robot process serving a live fleet server: an agronomist starts a run, the robot
(video-file camera, dry-run drive, no gyro or encoders) reports telemetry with the EKF's σ,
a pause holds it, a stop from the tablet ends the run, and the run log is written."""

from __future__ import annotations

import threading
from pathlib import Path

import httpx

from robot_agent.records import PerceptionRecord, RunMeta
from robot_agent.robot import RobotReport, run_configured
from robot_agent.robot_config import RobotConfig, load_robot_config
from robot_agent.run_log import read_log
from tests.fleet import Fleet, LiveServer
from tests.robot_agent.robot_files import KEY, PACKAGE, write_video
from tests.waiting import until


def _robot_config(
    tmp_path: Path,
    fleet: Fleet,
    server: LiveServer,
    trusted_keys: str = f'"{KEY}"',
    model_extra: str = "",
) -> RobotConfig:
    """robot.toml of a robot with a looping video camera and a dry-run drive, serving the
    fleet at ``server`` (the video and the key file are in ``tmp_path``)."""
    path = tmp_path / "robot.toml"
    path.write_text(
        f"""
[robot]
name = "field-robot"
log_dir = "logs"
[model]
package = "{PACKAGE}"
trusted_keys = [{trusted_keys}]
threads = 1
{model_extra}
[camera]
adapter = "opencv"
source = "row.avi"
loop = true
[drive]
adapter = "dry-run"
[fleet]
server = "{server.http}"
robot_id = {fleet.robot_id}
key_file = "robot.key"
outbox = "outbox.db"
"""
    )
    return load_robot_config(path)


def test_a_real_robot_process_serves_a_run_from_the_tablet(fleet: Fleet, tmp_path: Path) -> None:
    write_video(tmp_path / "row.avi", 40, (320, 240))
    (tmp_path / "robot.key").write_text(fleet.robot_key + "\n")
    with LiveServer(fleet.settings) as server:
        cfg = _robot_config(tmp_path, fleet, server)
        stop = threading.Event()
        reports: list[RobotReport] = []
        robot = threading.Thread(
            target=lambda: reports.append(run_configured(cfg, stop=stop, say=lambda m: None)),
            daemon=True,
        )
        robot.start()
        try:
            api, agro, viewer = (
                f"{server.http}/api/v1",
                fleet.auth("agronomist"),
                fleet.auth("viewer"),
            )
            me = until(
                lambda: httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()[
                    "model_version"
                ],
                30,
                "the robot's status",
            )
            field = httpx.post(
                f"{api}/fields",
                headers=agro,
                json={"name": "n", "crop": "corn", "row_spacing_m": 0.76},
            ).json()
            run = httpx.post(
                f"{api}/robots/{fleet.robot_id}/runs",
                headers=agro,
                json={
                    "field_id": field["id"],
                    "row": "4",
                    "speed_mps": 0.5,
                    "growth_stage": "late",
                },
            ).json()
            tel_url = f"{api}/robots/{fleet.robot_id}/telemetry?run_id={run['id']}"
            tel = until(
                lambda: (t := httpx.get(tel_url, headers=viewer).json())["total"] >= 3 and t,
                30,
                "telemetry of the run",
            )
            robot_url, commands = (
                f"{api}/robots/{fleet.robot_id}",
                f"{api}/robots/{fleet.robot_id}/commands",
            )
            httpx.post(commands, headers=agro, json={"name": "pause"})
            until(
                lambda: httpx.get(robot_url, headers=viewer).json()["mode"] == "paused",
                30,
                "the robot to say it is paused",
            )
            httpx.post(commands, headers=agro, json={"name": "stop"})  # a stop ends a pause too
            done = until(
                lambda: (
                    (r := httpx.get(f"{api}/runs/{run['id']}", headers=viewer).json())["end_reason"]
                    and r
                ),
                30,
                "the run's end",
            )
        finally:
            stop.set()
            robot.join(60)
    assert not robot.is_alive() and reports
    assert done["end_reason"] == "stopped" and done["model_version"] == me
    sample = tel["items"][0]
    assert sample["sigma_heading_deg"] is not None and sample["sigma_ratio"] is not None
    assert sample["yaw_rate_dps"] is None  # no gyro and no encoders: nothing measured
    (r,) = reports[0].runs
    assert r.outcome.end_reason == "stopped"
    assert r.log_path == tmp_path / "logs" / f"{run['id']}.mcap"
    msgs = read_log(r.log_path)
    assert isinstance(msgs[0][1], RunMeta) and msgs[0][1].robot == "field-robot"
    assert any(isinstance(m, PerceptionRecord) for _, m in msgs)


def test_a_real_robot_with_an_updater_takes_a_deploy_while_idle(
    fleet: Fleet, tmp_path: Path
) -> None:
    """`updater_dir` in [model]: a deploy from the server is downloaded, verified and
    self-tested between runs, and waits in shadow for a row's live frames."""
    from tests.sim.test_ota_rollout import OCTET, repack_shipped

    write_video(tmp_path / "row.avi", 40, (320, 240))
    (tmp_path / "robot.key").write_text(fleet.robot_key + "\n")
    test_key = fleet.signing_key.with_suffix(".pub")
    with LiveServer(fleet.settings) as server:
        api, admin, viewer = f"{server.http}/api/v1", fleet.auth("admin"), fleet.auth("viewer")
        up = httpx.post(
            f"{api}/models",
            content=repack_shipped(fleet.signing_key, "t-2"),
            headers={**admin, **OCTET},
        )
        assert up.status_code == 201, up.text
        cfg = _robot_config(
            tmp_path,
            fleet,
            server,
            trusted_keys=f'"{KEY}", "{test_key}"',
            model_extra='updater_dir = "models-ota"',
        )
        stop = threading.Event()
        errors: list[BaseException] = []

        def serve_robot() -> None:
            try:
                run_configured(cfg, stop=stop, say=lambda m: None)
            except BaseException as exc:  # shown by the test
                errors.append(exc)

        robot = threading.Thread(target=serve_robot, daemon=True)
        robot.start()
        try:
            until(
                lambda: httpx.get(f"{api}/robots/{fleet.robot_id}", headers=viewer).json()[
                    "model_version"
                ],
                30,
                "the robot's status",
            )
            sent = httpx.post(
                f"{api}/robots/{fleet.robot_id}/commands",
                headers=admin,
                json={"name": "deploy_model", "version": "t-2"},
            )
            assert sent.status_code == 201, sent.text
            seen: list[dict] = []

            def in_shadow() -> dict | None:
                u = httpx.get(f"{api}/robots/{fleet.robot_id}/updater", headers=viewer).json()
                seen.append(u)
                latest = u["latest"]
                return latest if latest and latest["state"] == "shadow" else None

            try:
                latest = until(in_shadow, 60, "the deploy in shadow")
            except AssertionError:
                cmd = httpx.get(f"{api}/commands/{sent.json()['id']}", headers=viewer).json()
                raise AssertionError(f"the updater reported {seen[-1]}; {errors}; {cmd}") from None
        finally:
            stop.set()
            robot.join(60)
    assert latest["version"] == "t-2" and latest["previous_version"] == "sim-0.4"
    assert any(p.name == "t-2" for p in (tmp_path / "models-ota").rglob("*"))  # stored
