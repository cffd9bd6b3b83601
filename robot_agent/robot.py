"""The robot process: the agent, its fleet link, run orders and run logs over the hardware
Protocols (DESIGN.md, "The agent loop"). A real robot (``cropfollow agent run``) and the
simulator (``cropfollow sim robot``, closed-loop runs) both run it; the simulator supplies
only hardware, and steps its world in lock-step.

- ``FleetLink``: the durable outbox, the ``FleetReporter`` that fills it and obeys commands,
  the ``LinkClient`` that keeps the WebSocket up, on a thread of its own, and the camera
  ``PreviewFeed`` (``robot_agent.preview``) that sends a watching tablet small JPEGs.
- ``fleet_step``: once per control step of a run, report and apply the fleet's commands; a
  pause holds the caller until resume or stop.
- ``serve_runs``: wait for run orders (``start_run`` commands) and drive each with the
  caller's ``drive`` function, then report the run's end.
- ``drive_realtime``: one run of the agent in real time on real hardware (threads, wall
  clock), with a run log, obeying the fleet when there is one.
- ``run_configured``: all of it from a robot's config (``robot_agent.robot_config``), with
  the hardware adapters it names (``robot_agent.adapters``), the model updater
  (``robot_agent.ota``) and the clip keeper (``robot_agent.clips``: clips around each
  intervention, help request, e-stop or trigger, uploaded between runs).
"""

from __future__ import annotations

import asyncio
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robot_agent.agent import Agent, AgentConfig, FramePerceiver, Hardware
from robot_agent.fleet import FleetReporter, RunOrder
from robot_agent.hardware import Camera, CameraFrame, Clock
from robot_agent.link import LinkClient, Outbox
from robot_agent.preview import PreviewFeed
from robot_agent.records import RunMeta
from robot_agent.run_log import RunLog

if TYPE_CHECKING:
    from robot_agent.clips.keeper import ClipKeeper
    from robot_agent.clips.tap import ClipTap
    from robot_agent.ota import LiveModels
    from robot_agent.robot_config import RobotConfig

PAUSE_POLL_S = 0.05  # a paused run looks for resume or stop this often (wall clock)
PAUSED_STATUS_S = 1.0  # ... and tells the server it is alive this often
IDLE_STATUS_S = 1.0  # an idle robot says it is alive this often
DRAIN_TIMEOUT_S = 30.0  # at exit, wait this long for the outbox to reach the server
SUPERVISE_HZ = 20.0  # real time: the fleet is stepped at the control rate


def ws_url(server: str) -> str:
    """The WebSocket base of a server's http(s) URL."""
    if server.startswith("https://"):
        return "wss://" + server[len("https://") :]
    if server.startswith("http://"):
        return "ws://" + server[len("http://") :]
    raise ValueError(f"the server URL must start with http:// or https://, got {server!r}")


class FleetLink:
    """Outbox + reporter + WebSocket client on their own thread. Use as a context manager:
    on exit the outbox is drained (up to ``drain_timeout_s``) and the link closed."""

    def __init__(
        self,
        server: str,
        robot_id: int,
        key: str,
        outbox_path: Path,
        model_version: str | None,
        agent_version: str,
        battery_pct: float | None = None,
        drain_timeout_s: float = DRAIN_TIMEOUT_S,
        stop: threading.Event | None = None,  # set when the link gives up
        tls: ssl.SSLContext | None = None,  # an https:// server's verification (RobotConfig)
    ) -> None:
        self.outbox = Outbox(outbox_path)
        self.reporter = FleetReporter(
            self.outbox, model_version, agent_version, battery_pct=battery_pct
        )
        self.preview = PreviewFeed()
        self.client = LinkClient(
            ws_url(server),
            robot_id,
            key,
            self.outbox,
            on_command=self.reporter.handle,
            agent_version=agent_version,
            tls=tls,
            preview=self.preview,
        )
        self.reporter.attach(self.client.notify)
        # the reporter's preview_wanted / offer_frame ask the feed (the simulator's closed
        # loop and drive_realtime offer their frames through them)
        self.reporter.preview = self.preview
        self.drain_timeout_s = drain_timeout_s
        self.failed = threading.Event()  # set when the link gave up (a refused key)
        self.failure: BaseException | None = None
        self._stop = stop
        self._loop = asyncio.new_event_loop()
        self._link_stop = asyncio.Event()
        self._thread = threading.Thread(target=self._run, name="fleet-link", daemon=True)

    def _run(self) -> None:
        try:
            self._loop.run_until_complete(self.client.run(self._link_stop))
        except BaseException as exc:  # a refused key: the caller stops serving and says why
            self.failure = exc
            self.failed.set()
            if self._stop is not None:
                self._stop.set()

    def __enter__(self) -> FleetLink:
        self._thread.start()
        self.reporter.status()
        return self

    def __exit__(self, *exc: object) -> None:
        deadline = time.monotonic() + self.drain_timeout_s
        while self.outbox.depth() and time.monotonic() < deadline and not self.failed.is_set():
            time.sleep(0.05)
        self._loop.call_soon_threadsafe(self._link_stop.set)
        self._thread.join(10)
        self.outbox.close()

    def raise_failure(self) -> None:
        if self.failure is not None:
            raise self.failure


def fleet_step(
    fleet: FleetReporter,
    agent: Agent,
    now_s: float,
    distance_m: float,
    stop: threading.Event | None = None,
    while_held: Callable[[], Any] | None = None,
) -> str:
    """Report this step and apply the fleet's commands; returns why the run must end now
    ("" to go on). A pause (or an open help request) holds the caller here (the simulator's
    world stands still; a real robot's agent keeps its drive stopped) until resume, stop,
    e-stop or ``stop``; ``while_held`` is called every ``PAUSE_POLL_S`` meanwhile (the camera
    preview: a person deciding how to help sees the robot's camera)."""
    reason = fleet.step(now_s, agent, distance_m) or ""
    if reason or not fleet.paused():
        return reason
    agent.held = True
    try:
        last_status = float("-inf")
        while fleet.paused() and not (stop is not None and stop.is_set()):
            if time.monotonic() - last_status >= PAUSED_STATUS_S:
                fleet.status(distance_m)  # mode "paused": the tablet shows the robot held
                last_status = time.monotonic()
            if while_held is not None:
                while_held()
            time.sleep(PAUSE_POLL_S)
    finally:
        agent.held = False
    return fleet.step(now_s, agent, distance_m) or ""


# What a real robot tells the person it asks when its safety latches "help" (perception
# unhealthy too long: DESIGN.md's safety states) — it cannot know more than its own reason.
SAFETY_HELP_REASON = (
    "stopped at {s:.1f} m: {why}. Check the row ahead and the camera, put it back in the "
    "lane if it has left it, then resume"
)


def ask_help_on_latch(fleet: FleetReporter, agent: Agent, distance_m: float, asked: bool) -> bool:
    """Ask the fleet for help once each time safety latches "help" (the robot has already
    stopped itself); returns whether this latch has been asked about. A person's "resume"
    resets the latch (FleetReporter.step), so the next latch asks again."""
    rec = agent.last_record
    if rec is None or rec.decision.state != "help":
        return False
    if asked or fleet.waiting_for_help():
        return True
    why = "; ".join(rec.decision.reasons) or "perception unhealthy"
    fleet.ask_help(distance_m, "safety_help", SAFETY_HELP_REASON.format(s=distance_m, why=why))
    return True


@dataclass(frozen=True)
class RunOutcome:
    distance_m: float
    end_reason: str  # RunEndedBody.end_reason: completed, stopped, estop, help, fault


def serve_runs(
    fleet: FleetReporter,
    drive: Callable[[RunOrder], RunOutcome],
    stop: threading.Event,
    runs: int | None = None,
    log: Callable[[str], Any] = print,
    while_idle: Callable[[], Any] | None = None,
) -> int:
    """Take run orders from the fleet and drive each until ``runs`` are done or ``stop`` is
    set; returns the runs driven. Idle, the robot reports its status every ``IDLE_STATUS_S``
    and calls ``while_idle`` every 50 ms (a real robot's camera preview between runs)."""
    done, last_status = 0, 0.0
    while not stop.is_set() and (runs is None or done < runs):
        order = fleet.take_run()
        if order is None:
            if time.monotonic() - last_status >= IDLE_STATUS_S:
                fleet.status()
                last_status = time.monotonic()
            if while_idle is not None:
                while_idle()
            stop.wait(0.05)
            continue
        a = order.args
        log(f"run {a.run_id}: row {a.row}, {a.growth_stage} stage, {a.speed_mps} m/s")
        outcome = drive(order)
        fleet.end_run(outcome.distance_m, outcome.end_reason)
        done += 1
        log(f"run {a.run_id}: {outcome.end_reason} after {outcome.distance_m:.1f} m")
    return done


class LastFrameCamera:
    """The agent's camera, keeping the last frame the agent read: the camera preview offers
    it rather than reading the camera a second time (a real camera's read takes the frame)."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self.last: CameraFrame | None = None

    def read(self) -> CameraFrame | None:
        frame = self.camera.read()
        if frame is not None:
            self.last = frame
        return frame

    def __getattr__(self, name: str) -> Any:  # the adapter's own extras (close, counters)
        return getattr(self.camera, name)


def offer_preview(fleet: FleetReporter, camera: LastFrameCamera, now_s: float) -> bool:
    """Offer the camera's last frame as a preview if the fleet wants one now; True if offered."""
    frame = camera.last
    if frame is None or frame.image.size == 0 or not fleet.preview_wanted(now_s):
        return False  # size 0: the simulator's frame events without pixels
    fleet.offer_frame(frame.image, now_s)
    return True


def idle_previews(fleet: FleetReporter, camera: Camera, clock: Clock) -> Callable[[], bool]:
    """Between runs no agent reads the camera: read it only when a watching tablet wants a
    frame (the adapter grabs continuously, so the frame read is the newest) and offer it.
    The function returns True when it offered one."""

    def offer() -> bool:
        if not fleet.preview_wanted(clock.now()):
            return False
        frame = camera.read()
        if frame is None or frame.image.size == 0:
            return False
        fleet.offer_frame(frame.image, clock.now())
        return True

    return offer


@dataclass
class RealtimeRun:
    """What one real-time run did: the agent (its records and timings) and how it ended."""

    agent: Agent
    outcome: RunOutcome
    log_path: Path | None


def drive_realtime(
    hardware: Hardware,
    perceiver: FramePerceiver | None,
    config: AgentConfig,
    *,
    duration_s: float | None = None,
    log_path: Path | None = None,
    meta: RunMeta | None = None,
    fleet: FleetReporter | None = None,
    stop: threading.Event | None = None,
    live_models: LiveModels | None = None,
    on_tick: Callable[[], Any] | None = None,
    clips: ClipTap | None = None,
) -> RealtimeRun:
    """One run in real time: the agent's threads drive the hardware while this thread
    integrates the distance from the encoders and steps the fleet at ``SUPERVISE_HZ``.
    Ends after ``duration_s`` ("completed"), when ``stop`` is set ("stopped"), or when the
    fleet says so (stop, e-stop). The drive is stopped on the way out. ``live_models`` (the
    model updater's, ``robot_agent.ota``) replaces ``perceiver``: the active model steers, a
    candidate in shadow runs beside it, a model on probation is watched; ``on_tick`` is
    called at ``SUPERVISE_HZ`` (the updater's step). ``clips`` (``robot_agent.clips``) sees
    the frames and results the agent reads, is stepped at ``SUPERVISE_HZ`` (and while a
    pause holds the robot), and is told of each help latch; the run's end writes its open
    clip."""
    stop = stop or threading.Event()
    log = RunLog(log_path, meta) if log_path is not None else None
    source = hardware.camera if clips is None else clips.camera(hardware.camera)
    camera = LastFrameCamera(source)  # previews: the frames perception reads
    made: list[Agent] = []  # the agent, for the shadow's EKF prediction
    if live_models is not None:
        perceiver = live_models.perceiver(lambda: made[0] if made else None)
    if clips is not None and perceiver is not None:
        perceiver = clips.perceiver(perceiver)
    agent = Agent(replace(hardware, camera=camera), perceiver, config, log)
    made.append(agent)
    if live_models is not None:
        live_models.start_run(agent)
    if clips is not None:
        clips.begin(agent)
    agent_stop = threading.Event()
    errors: list[BaseException] = []

    def run_agent() -> None:
        try:
            agent.run_realtime(float("inf"), agent_stop)
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    worker = threading.Thread(target=run_agent, name="agent", daemon=True)
    start = hardware.clock.now()
    distance_m, last = 0.0, start
    reason = ""
    asked = False  # safety's current "help" latch has been put to a person
    latched = False  # safety's "help" latch, as last seen (a clip at each new one)

    def while_held(f: FleetReporter) -> None:
        offer_preview(f, camera, hardware.clock.now())
        if clips is not None:
            clips.after_tick(distance_m)  # the agent reads frames while held: keep them

    worker.start()
    try:
        while worker.is_alive():
            time.sleep(1.0 / SUPERVISE_HZ)
            now = hardware.clock.now()
            odo = hardware.odometry.read()
            if odo is not None:
                distance_m += max(0.0, odo.speed_mps) * (now - last)
            last = now
            if live_models is not None:
                live_models.after_tick(agent, distance_m, now)
            if on_tick is not None:
                on_tick()
            if clips is not None:
                clips.after_tick(distance_m)
                rec = agent.last_record
                help_now = rec is not None and rec.decision.state == "help"
                if help_now and not latched:
                    why = "; ".join(rec.decision.reasons)  # type: ignore[union-attr]
                    clips.trigger("help_request", distance_m, "safety_help", why)
                latched = help_now
            if fleet is not None:
                asked = ask_help_on_latch(fleet, agent, distance_m, asked)
                reason = fleet_step(
                    fleet,
                    agent,
                    now,
                    distance_m,
                    stop,
                    while_held=lambda f=fleet: while_held(f),
                )
                offer_preview(fleet, camera, now)
            if stop.is_set():
                reason = reason or "stopped"
            if duration_s is not None and now - start >= duration_s:
                reason = reason or "completed"
            if reason:
                break
    finally:
        agent_stop.set()
        worker.join(5.0)
        hardware.drive.stop()
        if clips is not None:
            clips.finish()
        if log is not None:
            log.close()
    if errors:
        raise errors[0]
    return RealtimeRun(agent, RunOutcome(distance_m, reason or "fault"), log_path)


def clip_keeper(
    cfg: RobotConfig,
    *,
    reporter: FleetReporter | None,
    model_version: Callable[[], str | None],
    live_models: LiveModels | None,
    say: Callable[[str], Any],
) -> ClipKeeper | None:
    """The robot's clip keeper from ``[clips]`` (None without it, or with enabled = false):
    clips are written on a thread of their own; events go to the fleet (or are printed,
    alone); with a fleet the reporter answers ``capture_clip`` with it."""
    from robot_agent.clips.keeper import ClipKeeper

    cc = cfg.clips
    if cc is None or not cc.enabled:
        return None

    def on_event(name: str, level: str, detail: dict[str, Any]) -> None:
        if reporter is not None:
            reporter.event(name, detail, level)
        else:
            say(f"clips: {level} {name}: {detail.get('reason', detail)}")

    keeper = ClipKeeper(
        cfg.resolve(cc.folder),
        quota_bytes=cc.quota_bytes,
        robot_id=None if cfg.fleet is None else cfg.fleet.robot_id,
        intrinsics=cfg.intrinsics(),
        model_version=model_version,
        on_event=on_event,
        background=True,  # a clip's write and fsync must not hold the 20 Hz supervisor
        live_models=live_models,
    )
    if reporter is not None:
        reporter.clips = keeper.tap
    say(
        f"clips: {cfg.resolve(cc.folder)} ({len(keeper.store.entries())} kept, "
        f"{keeper.store.used_bytes() / 2**20:.1f} of {cc.quota_mib:g} MiB)"
    )
    return keeper


@dataclass
class RobotReport:
    """What ``run_configured`` did: each run, and the drive adapter (a dry run counts what
    it did not send)."""

    runs: list[RealtimeRun]
    drive: Any

    def lines(self) -> list[str]:
        out = []
        for r in self.runs:
            a = r.agent
            out.append(
                f"run log {r.log_path}: {r.outcome.end_reason} after {r.outcome.distance_m:.1f} m; "
                f"{a.frames_perceived} frames perceived, {len(a.updates)} fused, "
                f"{len(a.control_ms)} control steps; safety {a.safety.state}"
            )
        commands = getattr(self.drive, "commands", None)
        if commands is not None:
            out.append(f"dry run: {commands} drive commands computed, none sent")
        return out


def run_configured(
    cfg: RobotConfig,
    *,
    duration_s: float | None = None,
    stop: threading.Event | None = None,
    say: Callable[[str], Any] = print,
) -> RobotReport:
    """The robot process from its config (``cropfollow agent run``): load and verify the
    model, build the hardware adapters, then either drive one run alone (no ``[fleet]``:
    until ``duration_s`` or ``stop``) or serve the fleet's run orders until ``stop``."""
    from cropfollow import __version__
    from robot_agent.adapters import AdapterContext, load_adapter
    from robot_agent.adapters.dry_run import DRY_RUN_NOTICE, DryRunDrive
    from robot_agent.agent import model_perceiver
    from robot_agent.hardware import MonotonicClock
    from robot_agent.perception import Perception

    stop = stop or threading.Event()
    perception = Perception.from_file(
        cfg.resolve(cfg.model.package),
        [cfg.resolve(k) for k in cfg.model.trusted_keys],
        threads=cfg.model.threads,
        geometry=cfg.geometry(),
    )
    clock = MonotonicClock()
    ctx = AdapterContext(clock, perception.spec.width, perception.spec.height, cfg.config_dir)
    opened: list[Any] = []
    try:
        camera = load_adapter("camera", cfg.camera.adapter, cfg.camera.options(), ctx)
        opened.append(camera)
        drive = load_adapter("drive", cfg.drive.adapter, cfg.drive.options(), ctx)
        if isinstance(drive, DryRunDrive):
            say(DRY_RUN_NOTICE)
        imu = load_adapter("imu", cfg.imu.adapter, cfg.imu.options(), ctx)
        odometry = load_adapter("odometry", cfg.odometry.adapter, cfg.odometry.options(), ctx)
        opened += [drive, imu, odometry]
        hw = Hardware(camera, imu, odometry, drive, clock)
        lim = cfg.limits
        config = AgentConfig(
            system="cropfollow",
            use_imu=cfg.imu.adapter != "none",  # without a gyro: the wheel-speed difference
            cruise_speed_mps=lim.cruise_speed_mps,
            control_hz=lim.control_hz,
            pid_hz=lim.pid_hz,
            lane_width_m=lim.lane_width_m,
            log_frame_every=lim.log_frame_every,
        )
        agent_version = f"cropfollow-agent {__version__}"
        meta = RunMeta(
            seq=0,
            lane_width_m=lim.lane_width_m,
            system="cropfollow",
            use_imu=config.use_imu,
            robot=cfg.robot.name,
            model_version=perception.version,
            agent_version=agent_version,
        )
        log_dir = cfg.resolve(cfg.robot.log_dir)
        perceiver = model_perceiver(perception)
        runs: list[RealtimeRun] = []
        if cfg.fleet is None:
            name = time.strftime("%Y%m%d-%H%M%S")
            keeper = clip_keeper(
                cfg,
                reporter=None,
                model_version=lambda: perception.version,
                live_models=None,
                say=say,
            )
            try:
                runs.append(
                    drive_realtime(
                        hw,
                        perceiver,
                        config,
                        duration_s=duration_s,
                        log_path=log_dir / f"{cfg.robot.name}-{name}.mcap",
                        meta=meta,
                        stop=stop,
                        clips=None if keeper is None else keeper.tap,
                    )
                )
            finally:
                if keeper is not None:
                    keeper.close()
            return RobotReport(runs, drive)
        fc = cfg.fleet
        link = FleetLink(
            fc.server,
            fc.robot_id,
            cfg.fleet_key(),
            cfg.resolve(fc.outbox),
            perception.version,
            agent_version,
            stop=stop,
            tls=cfg.fleet_tls(),
        )
        # the updater is made before the link connects: a deploy waiting on the server
        # must find it, not a robot without one
        ota = None
        if cfg.model.updater_dir is not None:
            import httpx

            from robot_agent.ota import FleetUpdater

            tls = cfg.fleet_tls()
            ota = FleetUpdater(
                link.reporter,
                cfg.resolve(cfg.model.updater_dir),
                fc.server,
                cfg.fleet_key(),
                [cfg.resolve(k) for k in cfg.model.trusted_keys],
                cfg.resolve(cfg.model.package),
                threads=cfg.model.threads,
                transport=None if tls is None else httpx.HTTPTransport(verify=tls),
                geometry=cfg.geometry(),
            )
            say(
                f"model updater: {cfg.resolve(cfg.model.updater_dir)} "
                f"(active {ota.live.active.version})"
            )
        # before the link connects too: a capture_clip waiting on the server finds it
        keeper = clip_keeper(
            cfg,
            reporter=link.reporter,
            model_version=lambda: link.reporter.model_version,
            live_models=None if ota is None else ota.live,
            say=say,
        )
        if keeper is not None:
            import httpx

            tls = cfg.fleet_tls()
            keeper.start_upload(
                fc.server,
                fc.robot_id,
                cfg.fleet_key(),
                run_active=lambda: link.reporter.run_id is not None,
                transport=None if tls is None else httpx.HTTPTransport(verify=tls),
            )
        with link:
            idle = idle_previews(link.reporter, camera, clock)

            def while_idle() -> None:
                idle()
                if ota is not None:
                    ota.step()

            def drive_order(order: RunOrder) -> RunOutcome:
                speed = min(order.args.speed_mps, lim.cruise_speed_mps)  # the robot's limit wins
                if keeper is not None:
                    keeper.tap.run = order.args  # the run's tags on its clips
                run = drive_realtime(
                    hw,
                    perceiver,
                    replace(config, cruise_speed_mps=speed),
                    log_path=log_dir / f"{order.args.run_id}.mcap",
                    # the run log names the model that steers it: the updater's may be newer
                    meta=meta
                    if ota is None
                    else replace(meta, model_version=ota.live.active.version),
                    fleet=link.reporter,
                    stop=stop,
                    live_models=None if ota is None else ota.live,
                    on_tick=None if ota is None else ota.step,
                    clips=None if keeper is None else keeper.tap,
                )
                runs.append(run)
                return run.outcome

            try:
                serve_runs(link.reporter, drive_order, stop, None, say, while_idle=while_idle)
            finally:
                if ota is not None:
                    ota.close()
                if keeper is not None:
                    keeper.close()  # before the link drains: its events go with the rest
        link.raise_failure()
        return RobotReport(runs, drive)
    finally:
        for adapter in opened:
            close = getattr(adapter, "close", None)
            if callable(close):
                close()
