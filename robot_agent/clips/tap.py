"""The clip recorder wired to a running agent (docs/robot.md, "Clips").

``ClipTap`` sits between the agent and its camera and perceiver, as the robot process's
other wrappers do (``robot_agent.robot.LastFrameCamera``):

- ``camera(inner)``: every frame the agent reads is queued (a reference, no copy, no work on
  the perception thread);
- ``perceiver(inner)``: every result is kept by its frame's capture stamp;
- ``after_tick(distance_m)``, from the loop after each control step (the simulator's tick,
  the real robot's 20 Hz supervisor): the queued frames are JPEG-encoded with the agent's
  state of that step (its last control record, safety state, the encoders' speed and the
  run's distance) and go into the recorder's ring; the robot's own triggers are checked (σ
  high for a while, the e-stop latching, a person's ``capture_clip``, a candidate failing
  its shadow check); finished clips go to ``sink``;
- ``trigger(kind, distance_m, cause, detail)``: the loop's triggers (an intervention, a
  help request).

Every stamp is the agent's clock (``agent.hardware.clock``), the clock its frames carry.
``run`` (the ``start_run`` arguments: run, field, row, growth stage) is set by the robot
process before a run. ``begin(agent)`` at each run (and, in the simulator, each new row: its
clock restarts) and ``finish()`` at its end, which writes the open clip with the frames it
has. Between runs nothing reads the camera, so a ``capture_clip`` then is refused with the
reason.

Threads: ``camera`` and ``perceiver`` run on the agent's perception thread, ``request_capture``
on the link's; everything else on the loop's thread.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera as Intrinsics
from cropfollow.messages import InterventionCause, StartRunArgs
from robot_agent.clips.clipfile import (
    ClipTrigger,
    CommandRecord,
    EstimateRecord,
    OdometryRecord,
    PerceptionRecord,
    finite_or_none,
)
from robot_agent.clips.recorder import ClipContext, ClipRecorder, FinishedClip, Trigger
from robot_agent.clips.ring import ClipFrame, encode_jpeg
from robot_agent.clips.triggers import HighSigmaWatch, ShadowFailWatch
from robot_agent.records import Observation, state_sigmas

if TYPE_CHECKING:
    from robot_agent.agent import Agent, FramePerceiver
    from robot_agent.hardware import Camera, CameraFrame

MAX_QUEUED_FRAMES = 64  # [frames] waiting for the loop (a stalled loop drops the oldest)
MAX_KEPT_RESULTS = 64  # [results] perception results waiting for their frame


class _TapCamera:
    def __init__(self, inner: Camera, tap: ClipTap) -> None:
        self.inner, self._tap = inner, tap

    def read(self) -> CameraFrame | None:
        frame = self.inner.read()
        if frame is not None:
            self._tap._arrived(frame)
        return frame

    def __getattr__(self, name: str) -> Any:  # the adapter's own extras (close, counters)
        return getattr(self.inner, name)


class ClipTap:
    def __init__(
        self,
        recorder: ClipRecorder,
        sink: Callable[[FinishedClip], Any],
        *,
        robot_id: int | None,
        intrinsics: Intrinsics | None,
        model_version: Callable[[], str | None],
        render: Callable[[], NDArray[np.uint8]] | None = None,
        live_models: Any = None,  # robot_agent.ota.LiveModels: the shadow check's verdicts
        high_sigma: HighSigmaWatch | None = None,
    ) -> None:
        self.recorder, self.sink = recorder, sink
        self.robot_id = robot_id
        self.intrinsics = intrinsics or Intrinsics.default()
        self.model_version = model_version
        self.render = render  # frames without pixels (the simulator's noise mode)
        self.live_models = live_models
        self.high_sigma = high_sigma or HighSigmaWatch()
        self._shadow = ShadowFailWatch()
        self._lock = threading.Lock()
        self._queued: deque[CameraFrame] = deque(maxlen=MAX_QUEUED_FRAMES)
        self._results: OrderedDict[float, Observation | None] = OrderedDict()
        self._recent: OrderedDict[float, ClipFrame] = OrderedDict()
        self._capture_wanted = False
        self._agent: Agent | None = None
        self.run: StartRunArgs | None = None  # the run's tags; the robot process sets it
        self._safety = "nominal"
        self._distance_m = 0.0
        self._speed_mps = 0.0
        self._last_stamp_s = -math.inf
        self.frames_kept = 0
        self.clips_finished = 0

    # ---- the agent's side (perception thread) ----------------------------------------------
    def camera(self, inner: Camera) -> Camera:
        return _TapCamera(inner, self)  # type: ignore[return-value]

    def perceiver(self, inner: FramePerceiver) -> FramePerceiver:
        def run(frame: CameraFrame) -> Observation | None:
            obs = inner(frame)
            with self._lock:
                self._results[frame.stamp_s] = obs
                while len(self._results) > MAX_KEPT_RESULTS:
                    self._results.popitem(last=False)
            return obs

        return run

    def _arrived(self, frame: CameraFrame) -> None:
        with self._lock:
            if self._agent is not None:
                self._queued.append(frame)

    # ---- the fleet's side (link thread) ----------------------------------------------------
    def request_capture(self) -> tuple[bool, str]:
        """A person's ``capture_clip``: kept at the next tick (answer for the command's ack)."""
        with self._lock:
            if self._agent is None:
                return False, (
                    "no run in progress: the robot keeps frames only while it drives a row; "
                    "ask again during a run"
                )
            self._capture_wanted = True
        return True, (
            f"keeping a clip: {self.recorder.before_s:.0f} s before now and "
            f"{self.recorder.after_s:.0f} s after"
        )

    # ---- the loop's side -------------------------------------------------------------------
    def begin(self, agent: Agent) -> None:
        """A new run (or a simulated row, whose clock restarts): the open clip is written."""
        self._emit(self.recorder.reset())
        with self._lock:
            self._queued.clear()
            self._results.clear()
            self._capture_wanted = False
            self._agent = agent
        self._recent.clear()
        self._safety = agent.safety.state
        self._distance_m, self._speed_mps = 0.0, 0.0
        self._last_stamp_s = -math.inf
        self.high_sigma.reset()

    def finish(self) -> None:
        """The run's end: its last triggers, then the open clip with the frames it has."""
        if self._agent is None:
            return
        self._check_estop()
        self._emit(self.recorder.flush())
        with self._lock:
            self._agent = None
            self._queued.clear()
            self._capture_wanted = False
        self.run = None

    def trigger(
        self,
        kind: ClipTrigger,
        distance_m: float | None = None,
        cause: InterventionCause | None = None,
        detail: str = "",
    ) -> None:
        """A trigger now (the agent's clock); ``distance_m`` None: the last tick's."""
        agent = self._agent
        if agent is None:
            return
        self._take_frames()  # the frames up to the trigger are in the ring first
        d = self._distance_m if distance_m is None else distance_m
        now_s = agent.hardware.clock.now()
        self._emit(self.recorder.trigger(Trigger(kind, now_s, d, cause, detail), self._context()))

    def after_tick(self, distance_m: float) -> None:
        agent = self._agent
        if agent is None:
            return
        odo = agent.hardware.odometry.read()
        self._distance_m = distance_m
        self._speed_mps = 0.0 if odo is None else odo.speed_mps
        self._take_frames()
        self._check_estop()
        with self._lock:
            capture, self._capture_wanted = self._capture_wanted, False
        if capture:
            self.trigger("capture", detail="a person asked for a clip (capture_clip)")
        if self.live_models is not None:
            reason = self._shadow.observe(self.live_models)
            if reason is not None:
                self.trigger("shadow_disagreement", detail=reason)
        self._emit(self.recorder.poll(agent.hardware.clock.now()))

    # ---- inside ------------------------------------------------------------------------------
    def _context(self) -> ClipContext:
        r = self.run
        return ClipContext(
            robot_id=self.robot_id,
            run_id=None if r is None else r.run_id,
            field_id=None if r is None else r.field_id,
            row=None if r is None else r.row,
            growth_stage=None if r is None else r.growth_stage,
            model_version=self.model_version(),
            camera=self.intrinsics,
        )

    def _check_estop(self) -> None:
        agent = self._agent
        assert agent is not None
        state = agent.safety.state
        latched = state == "estop" and self._safety != "estop"
        self._safety = state
        if latched:
            events = agent.safety.events
            reasons = events[-1].reasons if events and events[-1].state == "estop" else ()
            self.trigger("estop", detail="; ".join(reasons))

    def _take_frames(self) -> None:
        """Queued frames into the ring with this step's state; results to their frames."""
        agent = self._agent
        assert agent is not None
        with self._lock:
            frames = list(self._queued)
            self._queued.clear()
            results = dict(self._results)
        rec = agent.last_record
        st = rec.state if rec is not None else agent.estimator.state
        sigma_h, sigma_d = state_sigmas(st)
        estimate = EstimateRecord(
            heading_deg=finite_or_none(st.heading_deg) or 0.0,
            distance_ratio=finite_or_none(st.distance_ratio) or 0.0,
            sigma_heading_deg=finite_or_none(sigma_h) or 0.0,
            sigma_ratio=finite_or_none(sigma_d) or 0.0,
            initialised=st.initialised,
        )
        command = (
            None
            if rec is None
            else CommandRecord(
                speed_mps=finite_or_none(rec.speed_mps) or 0.0,
                yaw_rate_radps=finite_or_none(rec.yaw_rate_ref_radps) or 0.0,
            )
        )
        odometry = OdometryRecord(
            distance_m=max(0.0, self._distance_m),
            speed_mps=finite_or_none(self._speed_mps) or 0.0,
        )
        version = self.model_version()
        safety = agent.safety.state
        for frame in frames:
            if frame.stamp_s <= self._last_stamp_s:
                continue  # the camera repeated a stamp: one frame per instant
            image = frame.image
            if image.size == 0:
                if self.render is None:
                    continue  # nothing to keep (a frame event without pixels)
                image = self.render()
            cf = ClipFrame(
                stamp_s=frame.stamp_s,
                jpeg=encode_jpeg(image),
                width=int(image.shape[1]),
                height=int(image.shape[0]),
                estimate=estimate,
                command=command,
                odometry=odometry,
                safety=safety,
                model_version=version,
            )
            self._last_stamp_s = frame.stamp_s
            self._emit(self.recorder.add_frame(cf))
            self.frames_kept += 1
            self._recent[frame.stamp_s] = cf
            while len(self._recent) > MAX_KEPT_RESULTS:
                self._recent.popitem(last=False)
        # results whose frame is in: attach, and judge σ in capture order
        matched = sorted(s for s in results if s in self._recent)
        for stamp in matched:
            obs = results[stamp]
            cf = self._recent.pop(stamp)
            with self._lock:
                self._results.pop(stamp, None)
            if obs is None:
                continue
            cf.perception = PerceptionRecord(
                heading_deg=finite_or_none(obs.heading_deg),
                distance_ratio=finite_or_none(obs.distance_ratio),
                sigma_heading_deg=finite_or_none(obs.sigma_heading_deg),
                sigma_ratio=finite_or_none(obs.sigma_ratio),
            )
            if self.high_sigma.observe(stamp, obs.sigma_heading_deg, obs.sigma_ratio):
                limits = (
                    f"σ_φ > {self.high_sigma.sigma_heading_deg:g}° or σ_d > "
                    f"{self.high_sigma.sigma_ratio:g} on {self.high_sigma.share:.0%} of "
                    f"{self.high_sigma.window_s:g} s of results"
                )
                d = self._distance_m
                self._emit(
                    self.recorder.trigger(
                        Trigger("high_sigma", stamp, d, None, limits), self._context()
                    )
                )

    def _emit(self, clips: list[FinishedClip]) -> None:
        for clip in clips:
            self.clips_finished += 1
            self.sink(clip)
