"""`cropfollow sim robot`: a simulated robot that works for the fleet server.

It connects as a real robot does (``robot_agent.link``: durable outbox, WebSocket, commands),
reports status, and waits. When an agronomist starts a run (``POST /robots/{id}/runs``) it
drives the row in the simulator with the real agent (``sim.closed_loop.run_loop``), sending
telemetry, interventions and the end of the run, and obeying pause, resume, stop and e-stop
as they come. The row is the shipped scenario of the run's growth stage (``STAGE_SCENARIO``),
a different field per run (seeded by the run id). With ``ask_for_help`` each intervention is
a help request the robot stands still on until a person answers it from the tablet. With
``clips_dir`` it keeps clips around each intervention, help request, e-stop or trigger as a
real robot does (``robot_agent.clips``), answers ``capture_clip``, and uploads them to the
server between runs (a clip a person requested, at once).
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass
from pathlib import Path

from cropfollow import __version__
from cropfollow.camera import Camera
from cropfollow.keypoints import CameraGeometry
from robot_agent.fleet import RunOrder
from robot_agent.probation import ProbationConfig
from robot_agent.robot import FleetLink, RunOutcome, serve_runs
from robot_agent.shadow import ShadowThresholds
from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL, LoopSpec, run_loop
from sim.scenario import CameraSpec, load_scenario
from sim.truth_log import TruthLog

STAGE_SCENARIO = {"early": "early-straight", "late": "late-curved"}  # the shipped rows


@dataclass(frozen=True)
class SimRobotSpec:
    server: str  # http://host:port
    robot_id: int
    key: str
    outbox: Path
    perception: str = "noise"
    model_path: Path = DEFAULT_MODEL
    key_paths: tuple[Path, ...] = (DEFAULT_KEY,)
    row_length_m: float = 50.0
    runs: int | None = None  # stop after this many runs (None: serve until interrupted)
    battery_pct: float = 100.0
    # an intervention asks the fleet for help and waits for a person's answer (resume, skip
    # the row, stop) instead of the simulated person resetting the robot at once
    ask_for_help: bool = False
    # with ask_for_help: the first run meets a scripted obstacle here and asks for help (a
    # demo of the help flow; sim.closed_loop.run_loop's obstacle_at_m)
    obstacle_first_run_at_m: float | None = None
    # the model updater's folder (robot_agent.ota): deploy_model commands are taken, the
    # models live here and the active one steers; needs perception "model"
    updater_dir: Path | None = None
    # the updater's checks (None: their documented defaults; tests shorten them)
    shadow: ShadowThresholds | None = None
    probation: ProbationConfig | None = None
    # where the robot keeps its clips (robot_agent.clips; the default quota); None: none
    clips_dir: Path | None = None
    # the simulator's ground truth of every frame, one file per run (sim.truth_log): what
    # the flywheel demo labels clips with in a person's place; None: none kept
    truth_dir: Path | None = None
    # the shipped scenario each growth stage drives (default STAGE_SCENARIO)
    stage_scenarios: tuple[tuple[str, str], ...] = ()
    # simulated seconds per wall second (1.0: a row takes as long as a robot would, for
    # people watching on a tablet); None: as fast as the CPU allows (sim.pacing)
    pace: float | None = None


def model_version(spec: SimRobotSpec) -> str:
    """The version this robot reports: the package's, marked when the error model stands in."""
    from cropfollow.modelpack import load_public_key, open_package

    pkg = open_package(spec.model_path, [load_public_key(p) for p in spec.key_paths])
    version = pkg.manifest.version
    return version if spec.perception == "model" else f"{version}+noise-model"


def serve(spec: SimRobotSpec, stop: threading.Event | None = None, log=print) -> int:  # type: ignore[no-untyped-def]
    """Serve runs until ``spec.runs`` are done or ``stop`` is set; returns the runs driven.
    The robot process (``robot_agent.robot``) does the fleet side; this supplies the world."""
    stop = stop or threading.Event()
    if spec.updater_dir is not None and spec.perception != "model":
        raise ValueError("a robot with a model updater steers with its model: --perception model")
    link = FleetLink(
        spec.server,
        spec.robot_id,
        spec.key,
        spec.outbox,
        model_version(spec),
        f"cropfollow-sim {__version__}",
        battery_pct=spec.battery_pct,
        stop=stop,  # a refused key ends the serving
    )

    runs_driven = 0
    ota = None
    if spec.updater_dir is not None:
        from robot_agent.ota import FleetUpdater

        ota = FleetUpdater(
            link.reporter,
            spec.updater_dir,
            spec.server,
            spec.key,
            list(spec.key_paths),
            spec.model_path,
            shadow=spec.shadow,
            probation=spec.probation,
            # the simulated robot's camera and mount, for keypoint models: every shipped
            # scenario keeps the default camera
            geometry=CameraGeometry(Camera.default(), 0.0, CameraSpec().pitch_deg),
        )

    keeper = None
    if spec.clips_dir is not None:
        from robot_agent.clips.keeper import ClipKeeper

        reporter = link.reporter
        keeper = ClipKeeper(
            spec.clips_dir,
            robot_id=spec.robot_id,
            intrinsics=None,  # the simulator's camera is the default one
            model_version=lambda: reporter.model_version,
            on_event=lambda name, level, detail: reporter.event(name, detail, level),
            background=False,  # lock-step: written on the loop's thread, deterministic
            live_models=None if ota is None else ota.live,
        )
        reporter.clips = keeper.tap
        keeper.start_upload(
            spec.server, spec.robot_id, spec.key, run_active=lambda: reporter.run_id is not None
        )

    def drive(order: RunOrder) -> RunOutcome:
        nonlocal runs_driven
        runs_driven += 1
        a = order.args
        if keeper is not None:
            keeper.tap.run = a
        seed = int.from_bytes(hashlib.sha256(a.run_id.encode()).digest()[:4], "big")
        scenarios = {**STAGE_SCENARIO, **dict(spec.stage_scenarios)}
        truth = None if spec.truth_dir is None else TruthLog(spec.truth_dir / f"{a.run_id}.jsonl")
        try:
            result = run_loop(
                LoopSpec(
                    scenario=load_scenario(scenarios[a.growth_stage]),
                    speed_mps=a.speed_mps,
                    distance_m=spec.row_length_m,
                    seed=seed,
                    perception=spec.perception,
                    model_path=spec.model_path,
                    key_paths=spec.key_paths,
                ),
                fleet=link.reporter,
                ask_for_help=spec.ask_for_help,
                obstacle_at_m=spec.obstacle_first_run_at_m if runs_driven == 1 else None,
                live_models=None if ota is None else ota.live,
                on_tick=None if ota is None else ota.step,
                clips=None if keeper is None else keeper.tap,
                truth=truth,
                pace=spec.pace,
            )
        finally:
            if truth is not None:
                truth.close()
        log(f"run {a.run_id}: {len(result.interventions)} intervention(s)")
        return RunOutcome(result.driven_m, result.end_reason)  # pushes are not driven

    try:
        with link:
            try:
                done = serve_runs(
                    link.reporter,
                    drive,
                    stop,
                    spec.runs,
                    log,
                    while_idle=None if ota is None else ota.step,
                )
            finally:
                if keeper is not None:
                    keeper.close()  # while the link is up: its last events go out with it
    finally:
        if ota is not None:
            ota.close()
    link.raise_failure()
    return done
