"""Closed-loop runs: the real agent (robot_agent.Agent) drives the simulated robot down rows,
and the run is scored as the paper scores field trials — distance per intervention.

An intervention is what a person would have had to do: the world records stalk contacts and
lane departures and puts the robot back in the lane centre; a robot that safety has kept
standing for ``STALL_S`` has also needed a person (who drives it ``STALL_PUSH_M`` on, past
the spot, and restarts it). After every
intervention the agent is reset as a person would reset it. A run chains fresh rows of the
scenario (new field seeds) until it has driven ``distance_m``, or gives up at
``MAX_TIME_FACTOR`` times the time that distance needs at cruise speed.

With a fleet and ``ask_for_help``, an intervention is instead what a robot on a farm does:
it stops, asks the fleet for help with the cause and a reason a person understands
(``HelpRequestBody``), and waits — simulated time stands still — for the person's answer:
``resume`` (the simulated person puts it back in the lane, as without help), ``skip_row`` or
``stop_run`` (the run ends). The server records the intervention from the answer, so the
robot sends none of its own. Once per step the loop offers the fleet's camera preview a
frame when a watching tablet wants one (rendered then, if perception renders none).

With ``clips`` (a ``robot_agent.clips.tap.ClipTap``) the run keeps clips as a robot does:
the tap wraps each row's camera and perceiver, is stepped after each tick, and is told of
each intervention (or help request) with its cause; without rendered frames (the error
model) it renders its own view of each frame, apart from the world's, so the run itself is
the same with or without clips.

Systems: ``cropfollow`` (camera perception — the shipped model on rendered frames, or its
error model on frame events), ``lidar`` (the LiDAR baseline's row fit on simulated scans),
``oracle`` (the true pose with small σ: what the estimator and controller do with perfect
perception). All use the same EKF, MPC, PID and safety.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cropfollow.camera import Camera
from cropfollow.keypoints import CameraGeometry
from cropfollow.messages import SYSTEMS, InterventionCause, System
from cropfollow.stats import per_intervention
from robot_agent.agent import EFFECTIVE_TRACK_M, Agent, AgentConfig, Hardware, model_perceiver
from robot_agent.fleet import FleetReporter
from robot_agent.hardware import CameraFrame
from robot_agent.records import Observation, RunMeta
from robot_agent.robot import PAUSE_POLL_S, PAUSED_STATUS_S, fleet_step
from robot_agent.row_visibility import VisibilityConfig
from robot_agent.run_log import RunLog
from sim.noise_perception import ErrorModel, NoisePerceiver
from sim.pacing import Pacer
from sim.render import FrameEffects, Renderer
from sim.robot import MAX_SPEED_MPS, TRACK_M
from sim.scenario import Scenario
from sim.world import SimWorld

if TYPE_CHECKING:
    from robot_agent.clips.tap import ClipTap
    from robot_agent.ota import LiveModels
    from sim.truth_log import TruthLog

PERCEPTION_MODES = ("noise", "model")
STALL_S = 5.0  # stopped by safety this long: a person has had to come
STALL_PUSH_M = 1.0  # ... and moves it on this far along the row before restarting it
MAX_TIME_FACTOR = 4.0  # give up at this multiple of distance / cruise speed
TRACE_HZ = 10.0  # trajectory samples per second kept for metrics and plots
MOVING_MPS = 0.05  # the body moves (its own true speed above this): time that counts as driving
ORACLE_SIGMA_HEADING_DEG = 0.5
ORACLE_SIGMA_RATIO = 0.01
# The shipped model, its key and its measured errors, in the repository's models/ (resolved
# against this file, so that a run works from any directory).
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"
DEFAULT_METRICS = MODELS_DIR / "report-sim-0.2" / "metrics.json"
DEFAULT_MODEL = MODELS_DIR / "cropfollow-perception-sim-0.4.cfpkg"
DEFAULT_KEY = MODELS_DIR / "cropfollow-dev.pub"
# What the robot tells the person it asks, per cause ({s}: metres along the run).
HELP_REASONS: dict[InterventionCause, str] = {
    "stalk_contact": "touched a stalk at {s:.1f} m: put it back in the lane",
    "lane_departure": "left the lane at {s:.1f} m: put it back in the lane",
}
STALL_HELP_REASON = (
    "stood still {stall_s:.0f} s at {s:.1f} m ({why}): move it on past the spot and resume"
)


def sim_geometry(spec: LoopSpec) -> CameraGeometry:
    """The simulated robot's camera for keypoint models: the renderer's default camera and
    the scenario's mount pitch (the calibration a real robot would have). The terrain's tilt
    under the robot comes per frame from the IMU (``CameraFrame.tilt_deg``) when the run uses
    the IMU."""
    return CameraGeometry(Camera.default(), 0.0, spec.scenario.camera.pitch_deg)


def sim_visibility(spec: LoopSpec) -> VisibilityConfig:
    """The row-visibility check's robot facts: the scenario's lane width and camera height
    (the defaults are TerraSentia's in 0.76 m rows, which misplace the check elsewhere)."""
    return VisibilityConfig(
        lane_width_m=spec.scenario.crop.row_spacing_m,
        camera_height_m=spec.scenario.camera.height_m,
    )


def _need(path: Path, what: str, option: str) -> Path:
    if not Path(path).is_file():
        raise ValueError(
            f"{what} {path} does not exist: give one with {option} (the shipped one lives in "
            "the repository's models/ folder)"
        )
    return path


@dataclass(frozen=True)
class LoopSpec:
    scenario: Scenario
    system: System = "cropfollow"
    use_imu: bool = True
    fps: float | None = None  # None: the scenario's camera rate
    speed_mps: float | None = None  # None: the scenario's cruise speed
    distance_m: float = 100.0
    seed: int = 0
    perception: str = "noise"
    model_path: Path = DEFAULT_MODEL
    key_paths: tuple[Path, ...] = (DEFAULT_KEY,)
    metrics_path: Path = DEFAULT_METRICS
    log_path: Path | None = None
    # the reference bends with the row's estimated curvature (False: the paper's straight
    # line); None: by what φ means, see curved_reference
    follow_curvature: bool | None = None
    # onnxruntime's intra-op threads for the network (None: the robot's own,
    # robot_agent.perception.DEFAULT_THREADS); a run's results do not depend on it
    inference_threads: int | None = None

    def __post_init__(self) -> None:
        if self.inference_threads is not None and self.inference_threads < 1:
            raise ValueError(f"inference threads must be at least 1, got {self.inference_threads}")
        if self.system not in SYSTEMS:
            raise ValueError(f"--system must be one of {', '.join(SYSTEMS)}, got {self.system!r}")
        if self.perception not in PERCEPTION_MODES:
            raise ValueError(
                f"--perception must be one of {', '.join(PERCEPTION_MODES)}, got {self.perception!r}"
            )
        if not self.distance_m > 0:
            raise ValueError(f"--distance must be positive, got {self.distance_m}")
        if self.fps is not None and not 0.5 <= self.fps <= 60:
            raise ValueError(f"--fps must lie in 0.5–60, got {self.fps}")
        if self.speed_mps is not None and not 0.05 <= self.speed_mps <= MAX_SPEED_MPS:
            raise ValueError(
                f"--speed must lie in 0.05–{MAX_SPEED_MPS:g} m/s, got {self.speed_mps:g}: the "
                f"simulated body's top speed is {MAX_SPEED_MPS:g} m/s (sim/robot.py MAX_SPEED_MPS)"
            )

    @property
    def curved_reference(self) -> bool:
        """Whether the reference bends with the row. By default only where φ is the heading to
        the row's tangent at the robot (the error model, the oracle, the LiDAR fit): the
        network's φ on a bend already leans into it, as the image shows the rows ahead
        turning, and bending the reference too cuts the corner twice (heldout-scurve-9m on
        rendered frames: 13.5 cm inside with the curved reference, 4.0 cm with the straight
        one; late-curved 10.2 and 3.4 cm; docs/control.md)."""
        if self.follow_curvature is not None:
            return self.follow_curvature
        return not (self.system == "cropfollow" and self.perception == "model")


@dataclass
class LoopResult:
    spec: LoopSpec
    distance_m: float
    interventions: list[dict[str, Any]]
    trace: dict[str, list[float]]
    control_ms: list[float]
    updates: dict[str, int]
    sim_time_s: float
    wall_s: float
    completed: bool
    metrics: dict[str, Any] = field(default_factory=dict)
    end_reason: str = ""  # completed, stopped, estop (a fleet command), fault (time limit)
    field_seeds: list[int] = field(default_factory=list)  # each row's field, in driving order
    pushed_m: float = 0.0  # of distance_m, what people moved a stopped robot on (not driven)
    moving_s: float = 0.0  # time the body itself moved (true speed above MOVING_MPS)
    # each time a lost row started a coast: where (s_m, run distance) and whether from the
    # row memory's lane line (from_line; robot_agent.row_memory)
    coasts: list[dict[str, Any]] = field(default_factory=list)
    # lane obstacles (tall weeds, lodged stalks) in the stretch covered: how many, and how
    # many no line of the body passes (sim.passability), a floor under the interventions
    lane_obstacles: dict[str, int] = field(default_factory=lambda: {"total": 0, "blocking": 0})

    @property
    def driven_m(self) -> float:
        """Metres the robot drove itself: the distance covered less what people pushed it."""
        return max(0.0, self.distance_m - self.pushed_m)

    @property
    def could_run(self) -> bool:
        """False when people moved the robot further than it drove: no autonomy to score."""
        return self.driven_m > self.pushed_m


def _oracle(world: SimWorld):  # type: ignore[no-untyped-def]
    def run(frame: CameraFrame) -> Observation | None:
        t = world.truth(annotation=False)
        if not 0.0 < t.distance_ratio < 1.0:
            return None
        return Observation(
            t.heading_deg,
            t.distance_ratio,
            ORACLE_SIGMA_HEADING_DEG,
            ORACLE_SIGMA_RATIO,
            frame.stamp_s,
            "oracle",
            one_row=True,  # the truth, from either row
        )

    return run


def _observed(perceiver, world: SimWorld, observe):  # type: ignore[no-untyped-def]
    def run(frame: CameraFrame) -> Observation | None:
        observe(world, frame)
        return perceiver(frame)  # type: ignore[no-any-return]

    return run


def _ask_and_wait(
    fleet: FleetReporter,
    agent: Agent,
    now_s: float,
    distance_m: float,
    cause: InterventionCause,
    reason: str,
    still: Callable[[], np.ndarray],
) -> tuple[str, str | None]:
    """Ask the fleet for help and hold the world still until a person answers (or the run
    is stopped or e-stopped); returns (why the run must end, "" to go on; the answer).

    It holds as ``fleet_step`` holds a pause (status every ``PAUSED_STATUS_S``, a wall-clock
    poll); meanwhile a tablet that watches the waiting robot is sent ``still()``, the view
    where it stopped, which the person is asked about (rendered once, when first wanted)."""
    help_id = fleet.ask_help(distance_m, cause, reason)
    end_reason = fleet.step(now_s, agent, distance_m) or ""
    frame: np.ndarray | None = None
    agent.held = True
    try:
        last_status = float("-inf")
        while not end_reason and fleet.paused():
            if time.monotonic() - last_status >= PAUSED_STATUS_S:
                fleet.status(distance_m)  # mode "help": the tablet shows the robot waiting
                last_status = time.monotonic()
            if fleet.preview_wanted(now_s):
                frame = still() if frame is None else frame
                fleet.offer_frame(frame, now_s)
            time.sleep(PAUSE_POLL_S)
    finally:
        agent.held = False
    end_reason = end_reason or fleet.step(now_s, agent, distance_m) or ""
    answer = fleet.help_answer(help_id)
    return end_reason, None if answer is None else answer.answer


class _PreviewFrames:
    """The frame a watching tablet is sent: what the camera sees now, rendered without the
    capture effects (blur, noise) and apart from the world's own frames, so a preview changes
    nothing a run measures; one renderer per row's field, made when first wanted."""

    def __init__(self) -> None:
        self._renderer: Renderer | None = None
        self._world: SimWorld | None = None

    def frame(self, world: SimWorld) -> np.ndarray:
        if self._world is not world:
            self._world = world
            self._renderer = Renderer(world.field, world.camera_model)
        assert self._renderer is not None
        return self._renderer.render(world.camera_pose(), FrameEffects())


def _scenario_for(spec: LoopSpec, row: int) -> Scenario:
    sc = spec.scenario
    cam = sc.camera if spec.fps is None else replace(sc.camera, fps=spec.fps)
    robot = sc.robot if spec.speed_mps is None else replace(sc.robot, speed_mps=spec.speed_mps)
    # a different field per (seed, row), the same for every system: paired comparisons
    return replace(sc, camera=cam, robot=robot, seed=sc.seed * 1_000_003 + spec.seed * 1009 + row)


# A scripted obstacle (the demo's): what the robot tells the person at it.
OBSTACLE_HELP_REASON = (
    "a fallen stalk lies across the row at {s:.1f} m and the robot cannot pass it: lift it "
    "clear, then resume"
)


def run_loop(
    spec: LoopSpec,
    fleet: FleetReporter | None = None,
    ask_for_help: bool = False,
    obstacle_at_m: float | None = None,
    live_models: LiveModels | None = None,
    on_tick: Callable[[], Any] | None = None,
    clips: ClipTap | None = None,
    truth: TruthLog | None = None,
    observe: Callable[[SimWorld, CameraFrame], Any] | None = None,
    pace: float | None = None,
) -> LoopResult:
    """Drive the agent in the simulated field until ``spec.distance_m`` is covered.

    With ``fleet``, the run reports to the fleet server as a robot would (telemetry, status,
    interventions) and obeys its commands: a pause holds the simulation still, a stop or an
    e-stop ends the run early (``LoopResult.end_reason``). With ``ask_for_help`` too, each
    intervention is a help request the run waits on (see the module's notes); each entry of
    ``LoopResult.interventions`` then has the person's ``answer`` (None: none came).
    ``obstacle_at_m`` puts a scripted obstacle (a fallen stalk) across the run's path at that
    distance: the robot stops there and asks for help, so a demo shows the help flow without
    waiting for a real intervention (with the simulator's error model, one in kilometres).
    ``live_models`` (with ``perception="model"``): the models on the camera's frames come
    from the robot's updater (``robot_agent.ota``: the active one steers, a candidate in
    shadow runs beside it, a model on probation is watched) instead of ``spec.model_path``;
    ``on_tick`` is called after every control tick (the updater's step). ``truth`` (a
    ``sim.truth_log.TruthLog``) records the ground truth of every frame the agent reads.
    ``observe(world, frame)`` is shown every camera frame the agent reads, rendered, before
    the perceiver sees it (``sim.error_fit`` measures the network on an oracle's run so).
    ``pace`` holds the run to the wall clock (simulated seconds per wall second, 1.0 real
    time: a simulated robot that people watch, ``sim.pacing``); None runs as fast as it can."""
    if live_models is not None and not (spec.system == "cropfollow" and spec.perception == "model"):
        raise ValueError("live_models needs the cropfollow system with perception 'model'")
    if ask_for_help and fleet is None:
        raise ValueError("ask_for_help needs a fleet to ask: give run_loop a FleetReporter")
    if obstacle_at_m is not None and not (ask_for_help and obstacle_at_m >= 0):
        raise ValueError("obstacle_at_m needs ask_for_help (and a distance ≥ 0 m)")
    if clips is not None and spec.system == "lidar":
        raise ValueError("clips are camera frames: the lidar system has none to keep")
    pacer = None if pace is None else Pacer(pace)
    wall0 = time.perf_counter()
    end_reason = ""
    perception_model = None
    error_model = None
    if spec.system == "cropfollow" and live_models is None:
        if spec.perception == "model":
            from robot_agent.perception import DEFAULT_THREADS, Perception

            model = _need(spec.model_path, "the model package", "--model")
            keys = [_need(k, "the trusted key", "--key") for k in spec.key_paths]
            perception_model = Perception.from_file(
                model,
                keys,
                threads=spec.inference_threads or DEFAULT_THREADS,
                geometry=sim_geometry(spec),
                visibility=sim_visibility(spec),
            )
        else:
            error_model = ErrorModel.from_metrics(
                _need(spec.metrics_path, "the error model's metrics", "--metrics")
            )
    speed = spec.speed_mps or spec.scenario.robot.speed_mps
    time_limit = MAX_TIME_FACTOR * spec.distance_m / speed
    log = (
        RunLog(
            spec.log_path,
            RunMeta(
                seq=0,
                scenario=spec.scenario.name,
                system=spec.system,
                use_imu=spec.use_imu,
                seed=spec.seed,
                lane_width_m=spec.scenario.crop.row_spacing_m,
            ),
        )
        if spec.log_path
        else None
    )
    trace: dict[str, list[float]] = {
        "distance_m": [],
        "offset_m": [],
        "heading_deg": [],
        "half_width_m": [],
        "driven_m": [],  # metres driven by the robot itself up to the sample (pushes excluded)
        "row_curvature_per_m": [],  # the lane centre's curvature there, left +
    }
    interventions: list[dict[str, Any]] = []
    control_ms: list[float] = []
    updates: dict[str, int] = {}
    done_m, sim_t, row = 0.0, 0.0, 0
    pushed_m, moving_s = 0.0, 0.0
    field_seeds: list[int] = []
    coasts: list[dict[str, Any]] = []
    lane_obstacles = {"total": 0, "blocking": 0}
    rng = np.random.default_rng([spec.seed, 17])
    previews = _PreviewFrames()
    try:
        while done_m < spec.distance_m - 1e-6 and sim_t < time_limit:
            sc = _scenario_for(spec, row)
            field_seeds.append(sc.seed)
            world = SimWorld(
                sc,
                render_frames=(spec.system == "cropfollow" and spec.perception == "model")
                or observe is not None,
                frame_events=spec.system != "lidar",
                lidar=spec.system == "lidar",
            )
            agent_now: list[Agent] = []  # the row's agent, made after its perceiver
            if live_models is not None:
                perceiver = live_models.perceiver(lambda box=agent_now: box[0] if box else None)
            elif spec.system == "cropfollow":
                perceiver = (
                    model_perceiver(perception_model)
                    if perception_model is not None
                    else NoisePerceiver(world, error_model, rng)  # type: ignore[arg-type]
                )
            elif spec.system == "oracle":
                perceiver = _oracle(world)
            else:
                perceiver = None
            if observe is not None and perceiver is not None:
                perceiver = _observed(perceiver, world, observe)
            if clips is not None and perceiver is not None:
                perceiver = clips.perceiver(perceiver)
                # frame events carry no pixels without rendering: the clip renders its own
                # (no capture effects, apart from the world's frames: the run is unchanged)
                clips.render = partial(previews.frame, world)
            camera = world.camera if truth is None else truth.camera(world.camera, world)
            hw = Hardware(
                camera if clips is None else clips.camera(camera),
                world.imu,
                world.odometry,
                world.drive,
                world.clock,
                world.lidar if spec.system == "lidar" else None,
            )
            agent = Agent(
                hw,
                perceiver,
                AgentConfig(
                    system="lidar" if spec.system == "lidar" else "cropfollow",
                    use_imu=spec.use_imu,
                    cruise_speed_mps=speed,
                    lane_width_m=sc.crop.row_spacing_m,
                    # the calibration a robot of this size would have (robot.toml); exactly
                    # the default's for TerraSentia's track
                    effective_track_m=EFFECTIVE_TRACK_M * sc.robot.track_m / TRACK_M,
                    follow_curvature=spec.curved_reference,
                ),
                log,
            )
            agent_now.append(agent)
            if live_models is not None:
                live_models.start_run(agent)
            if clips is not None:
                clips.begin(agent)  # the row's world has its own clock
            seen, stalled_since = 0, None
            coasts_seen = 0  # of this row's agent's coasts, those already recorded
            still = partial(previews.frame, world)  # the camera's view now, for a preview
            trace_every = max(1, round(1.0 / (TRACE_HZ * world.dt_s)))
            step = 0
            row_start = done_m
            while (
                not world.done
                and row_start + world.distance_m < spec.distance_m
                and sim_t + world.t_s < time_limit
            ):
                world.step()
                agent.tick()
                step += 1
                if world.body.state.true_speed_mps > MOVING_MPS:
                    moving_s += world.dt_s
                now_s, s_m = sim_t + world.t_s, row_start + world.distance_m
                if live_models is not None:
                    live_models.after_tick(agent, s_m, now_s)
                if on_tick is not None:
                    on_tick()
                if pacer is not None:
                    pacer.step(now_s)
                if len(agent.coast_from_line) > coasts_seen:
                    coasts.extend(
                        {"s_m": s_m, "from_line": f} for f in agent.coast_from_line[coasts_seen:]
                    )
                    coasts_seen = len(agent.coast_from_line)
                if clips is not None:
                    clips.after_tick(s_m)
                if fleet is not None:
                    # a pause holds the world still: fleet_step returns on resume or stop
                    end_reason = fleet_step(fleet, agent, now_s, s_m)
                    if end_reason:
                        break
                    if fleet.preview_wanted(now_s):
                        fleet.offer_frame(still(), now_s)
                    if obstacle_at_m is not None and s_m >= obstacle_at_m:
                        obstacle_at_m = None  # once: the person lifts it clear
                        interventions.append(
                            {"s_m": s_m, "cause": "other", "row": row, "t_s": now_s}
                        )
                        if clips is not None:
                            clips.trigger("help_request", s_m, "other")
                        end_reason, interventions[-1]["answer"] = _ask_and_wait(
                            fleet, agent, now_s, s_m, "other",
                            OBSTACLE_HELP_REASON.format(s=s_m), still,
                        )  # fmt: skip
                        if end_reason:
                            break
                        agent.reset_safety("intervention: obstacle lifted clear")
                if len(world.interventions) > seen:
                    for iv in world.interventions[seen:]:
                        record: dict[str, Any] = {
                            "s_m": s_m,
                            "cause": iv.cause,
                            "row": row,
                            "t_s": sim_t + iv.t_s,
                        }
                        if iv.blocked:
                            record["blocked"] = True
                        interventions.append(record)
                        if live_models is not None:
                            live_models.intervention(now_s, record["cause"])
                        if clips is not None:
                            asks = fleet is not None and ask_for_help
                            kind = "help_request" if asks else "intervention"
                            clips.trigger(kind, s_m, iv.cause)
                        if fleet is not None and ask_for_help:
                            # the world has put it back in the lane; on resume, so has the
                            # person: the agent is reset below, as without help
                            reason = HELP_REASONS[iv.cause].format(s=s_m)
                            end_reason, record["answer"] = _ask_and_wait(
                                fleet, agent, now_s, s_m, iv.cause, reason, still
                            )
                            if end_reason:
                                break
                        elif fleet is not None:
                            fleet.intervention(s_m, iv.cause)
                    seen = len(world.interventions)
                    if end_reason:
                        break
                    agent.reset_safety("intervention: put back in the lane")
                    stalled_since = None
                rec = agent.last_record
                if rec is not None and not rec.decision.may_drive:
                    stalled_since = world.t_s if stalled_since is None else stalled_since
                    if world.t_s - stalled_since >= STALL_S:
                        why = (
                            rec.decision.reasons[0] if rec.decision.reasons else rec.decision.state
                        )
                        record = {
                            "s_m": s_m,
                            "cause": "stalled",
                            "note": why,
                            "row": row,
                            "t_s": now_s,
                        }
                        interventions.append(record)
                        if live_models is not None:
                            live_models.intervention(now_s, record["cause"])
                        if clips is not None:
                            asks = fleet is not None and ask_for_help
                            kind = "help_request" if asks else "intervention"
                            clips.trigger(kind, s_m, "stalled", why)
                        if fleet is not None and ask_for_help:
                            reason = STALL_HELP_REASON.format(stall_s=STALL_S, s=s_m, why=why)
                            end_reason, record["answer"] = _ask_and_wait(
                                fleet, agent, now_s, s_m, "stalled", reason, still
                            )
                            if end_reason:
                                break
                        elif fleet is not None:
                            fleet.intervention(s_m, "stalled", why)
                        # the person drives it past the spot it stopped at, then restarts it
                        s_now, _, _ = world.lane_position()
                        world.place_in_lane(s_now + STALL_PUSH_M)
                        # the world counts the move as progress along the row: it is not driven
                        pushed_m += max(0.0, world.lane_position()[0] - s_now)
                        agent.reset_safety("intervention: stopped robot moved on and restarted")
                        stalled_since = None
                else:
                    stalled_since = None
                if step % trace_every == 0:
                    s, e, heading = world.lane_position()
                    dl, dr = world.field.lane_distances(s, e)
                    trace["distance_m"].append(row_start + world.distance_m)
                    trace["offset_m"].append(0.5 * (dr - dl))
                    trace["heading_deg"].append(math.degrees(heading))
                    trace["half_width_m"].append(0.5 * (dl + dr))
                    trace["driven_m"].append(row_start + world.distance_m - pushed_m)
                    trace["row_curvature_per_m"].append(
                        float(np.interp(s, world.field.centre.s, world.field.centre.curvature))
                    )
            done_m = row_start + world.distance_m
            sim_t += world.t_s
            if world.field.stalk_obstacle_id is not None:
                # the obstacles in the stretch it covered, and those no line passes: the floor
                # under its interventions
                reached = world.lane_position()[0]
                here = [o for o in world.passability.obstacles if o.s_from_m <= reached]
                lane_obstacles["total"] += len(here)
                lane_obstacles["blocking"] += sum(not o.passable for o in here)
            control_ms += agent.control_ms
            for u in agent.updates:
                updates[u.outcome] = updates.get(u.outcome, 0) + 1
            row += 1
            if end_reason:
                break
    finally:
        if clips is not None:
            clips.finish()  # the open clip, with the frames it has
        if log is not None:
            log.close()
    result = LoopResult(
        spec,
        done_m,
        interventions,
        trace,
        control_ms,
        updates,
        sim_t,
        time.perf_counter() - wall0,
        done_m >= spec.distance_m - 1e-6,
        end_reason=end_reason or ("completed" if done_m >= spec.distance_m - 1e-6 else "fault"),
        field_seeds=field_seeds,
        pushed_m=pushed_m,
        moving_s=moving_s,
        lane_obstacles=lane_obstacles,
        coasts=coasts,
    )
    result.metrics = loop_metrics(result)
    return result


def _driven_weights(trace: dict[str, list[float]]) -> np.ndarray:
    """Each trajectory sample's weight: the metres the robot drove itself since the previous
    sample, so that a robot standing still (or being pushed) adds nothing to an RMSE."""
    driven = np.asarray(trace.get("driven_m", []), float)
    return np.diff(driven, prepend=0.0).clip(min=0.0) if len(driven) else driven


def _weighted_rms(values: list[float], weights: np.ndarray) -> float:
    if not len(values) or not weights.sum() > 0:
        return math.nan
    v = np.asarray(values, float)
    return float(np.sqrt(np.sum(weights * v**2) / weights.sum()))


def _weighted_p95_abs(values: list[float], weights: np.ndarray) -> float:
    if not len(values) or not weights.sum() > 0:
        return math.nan
    v = np.abs(np.asarray(values, float))
    order = np.argsort(v)
    cum = np.cumsum(weights[order]) / weights.sum()
    return float(v[order][min(int(np.searchsorted(cum, 0.95)), len(v) - 1)])


CORNER_MIN_CURVATURE_PER_M = 1.0 / 20.0  # bends this tight or tighter count as corners


def _corner_cut(trace: dict[str, list[float]], weights: np.ndarray) -> float:
    """How far the robot sat inside the bends, on average over the metres it drove where the
    row bends with a radius of 20 m or less (m, positive inside; NaN without such bends):
    the offset from the lane centre towards the bend's centre."""
    k = np.asarray(trace.get("row_curvature_per_m", []), float)
    if not len(k) or len(k) != len(weights):
        return math.nan
    bend = np.abs(k) >= CORNER_MIN_CURVATURE_PER_M
    w = weights * bend
    if not w.sum() > 0:
        return math.nan
    inside = np.asarray(trace["offset_m"], float) * np.sign(k)
    return float(np.sum(w * inside) / w.sum())


def loop_metrics(r: LoopResult) -> dict[str, Any]:
    """The run's figures. Distances are what the robot drove itself: metres a person pushed
    a stopped robot on are not driven metres (``pushed_m``), and a robot that people moved
    further than it drove "could not run" (``could_run`` false: its RMSEs are NaN, written
    as null). RMSEs weight each trajectory sample by the metres driven since the last one,
    so standing still adds nothing."""
    n = len(r.interventions)
    driven = r.driven_m
    per = per_intervention(driven, n)
    weights = _driven_weights(r.trace)
    could_run = r.could_run
    causes: dict[str, int] = {}
    for iv in r.interventions:
        key = iv["cause"].split(":")[0]
        causes[key] = causes.get(key, 0) + 1
    ms = np.asarray(r.control_ms) if r.control_ms else np.zeros(1)
    total_updates = sum(r.updates.values())
    return {
        "scenario": r.spec.scenario.name,
        "system": r.spec.system,
        "imu": r.spec.use_imu,
        "perception": r.spec.perception if r.spec.system == "cropfollow" else r.spec.system,
        "fps": r.spec.fps or r.spec.scenario.camera.fps,
        "speed_mps": r.spec.speed_mps or r.spec.scenario.robot.speed_mps,
        "seed": r.spec.seed,
        "field_seeds": r.field_seeds,  # paired comparisons drive the same fields
        "distance_m": driven,  # driven by the robot itself
        "covered_m": r.distance_m,  # along the row, pushes included
        "pushed_m": r.pushed_m,
        "could_run": could_run,
        # the speed actually driven: metres driven over the time the body moved
        "driven_speed_mps": driven / r.moving_s if r.moving_s > 0 else 0.0,
        "completed": r.completed,
        "interventions": n,
        "m_per_intervention": per.point_or_inf_m(),
        # distance per intervention, 95% (Garwood): D / upper rate … D / lower rate
        "m_per_intervention_95": list(per.interval_or_inf_m()),
        "interventions_by_cause": causes,
        # at lane obstacles no line of the body passes (a person clears them for any robot)
        "blocked_interventions": sum(bool(iv.get("blocked")) for iv in r.interventions),
        "lane_obstacles": dict(r.lane_obstacles),
        "cross_track_rmse_m": _weighted_rms(r.trace["offset_m"], weights)
        if could_run
        else math.nan,
        "cross_track_p95_m": _weighted_p95_abs(r.trace["offset_m"], weights)
        if could_run
        else math.nan,
        "heading_rmse_deg": _weighted_rms(r.trace["heading_deg"], weights)
        if could_run
        else math.nan,
        "corner_cut_m": _corner_cut(r.trace, weights) if could_run else math.nan,
        "follow_curvature": r.spec.curved_reference,
        "control_p50_ms": float(np.median(ms)),
        "control_p99_ms": float(np.percentile(ms, 99)),
        "perception_updates": total_updates,
        "perception_gated_share": r.updates.get("gated", 0) / total_updates
        if total_updates
        else 0.0,
        "sim_time_s": r.sim_time_s,
        "wall_s": r.wall_s,
        "realtime_factor": r.sim_time_s / max(r.wall_s, 1e-9),
    }


INTERVENTION_BGR = (0, 0, 220)  # red
BLOCKED_BGR = (160, 0, 140)  # purple: at a lane obstacle no line of the body passes


def trajectory_plot(r: LoopResult, path: Path) -> None:
    """Lateral offset from the lane centre against distance, lane edges, interventions."""
    import cv2

    w, h, pad = 900, 300, 40
    img = np.full((h, w, 3), 255, np.uint8)
    d = np.asarray(r.trace["distance_m"])
    off = np.asarray(r.trace["offset_m"])
    half = np.asarray(r.trace["half_width_m"])
    span = max(float(d.max()) if len(d) else 1.0, 1.0)
    ymax = 0.5

    def px(x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return (
            (pad + np.asarray(x) / span * (w - 2 * pad)).astype(np.int32),
            (h / 2 - np.asarray(y) / ymax * (h / 2 - pad)).astype(np.int32),
        )

    cv2.rectangle(img, (pad, pad), (w - pad, h - pad), (200, 200, 200), 1)
    for sign in (1, -1):
        if len(d):
            xs, ys = px(d, sign * half)
            cv2.polylines(img, [np.stack([xs, ys], 1)], False, (60, 140, 60), 1)
    xs, ys = px(np.array([0, span]), np.array([0, 0]))
    cv2.line(img, (int(xs[0]), int(ys[0])), (int(xs[1]), int(ys[1])), (180, 180, 180), 1)
    if len(d):
        xs, ys = px(d, off)
        cv2.polylines(img, [np.stack([xs, ys], 1)], False, (200, 80, 20), 1, cv2.LINE_AA)
    for iv in r.interventions:
        x, _ = px(iv["s_m"], 0.0)
        colour = BLOCKED_BGR if iv.get("blocked") else INTERVENTION_BGR
        cv2.line(img, (int(x), pad), (int(x), h - pad), colour, 1)
    m = r.metrics
    rmse = (
        f"cross-track RMSE {m['cross_track_rmse_m'] * 100:.1f} cm"
        if m["could_run"]
        else f"could not run (pushed {m['pushed_m']:.0f} m)"
    )
    title = (
        f"{m['scenario']} / {m['system']}{'' if m['imu'] else ' w/o IMU'} / {m['perception']}: "
        f"{m['distance_m']:.0f} m driven, {m['interventions']} interventions, {rmse}"
    )
    cv2.putText(img, title, (pad, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(
        img,
        "lateral offset (m), +0.5 .. -0.5; red: interventions"
        + ("; purple: at obstacles no line passes" if m.get("blocked_interventions") else ""),
        (pad, h - 12),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        (80, 80, 80),
        1,
        cv2.LINE_AA,
    )
    cv2.putText(
        img,
        f"{span:.0f} m",
        (w - pad - 40, h - 12),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        (80, 80, 80),
        1,
        cv2.LINE_AA,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def write_json(metrics: dict[str, Any], path: Path) -> None:
    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None  # JSON has no infinity: no intervention → no finite distance per one
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(metrics), indent=2) + "\n")
