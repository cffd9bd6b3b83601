"""The model updater wired into the robot: deploy commands in, update states out, and the
checks fed on live frames (DESIGN.md, "Model packages and OTA"; docs/ota.md).

- ``LiveModels`` holds the models that see the camera's frames: the active one steers; a
  candidate in shadow runs on the same frame beside it and never steers (its outputs go to
  the ``ShadowJudge`` with the EKF's prediction); while a new model is on probation its
  results, the estimator's verdict on each, safety stops, interventions and distance go to
  the ``ProbationWatch``. Its ``perceiver`` is the agent's ``FramePerceiver``.
- ``FleetUpdater`` builds the ``Updater`` with the robot's callbacks: a run is active while
  the fleet reporter has one; activation only when no run is active and the robot is not
  e-stopped; each state change goes into the outbox as an ``UpdateStateBody`` (the durable
  outbox delivers it after a dropped link too); the model steering the next run is the one
  ``current`` points at. The robot's loop calls ``step()`` (between runs and during them).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cropfollow.keypoints import CameraGeometry
from cropfollow.messages import Command, DeployModelArgs
from cropfollow.modelpack import load_public_key
from robot_agent.agent import Agent, FramePerceiver
from robot_agent.hardware import CameraFrame
from robot_agent.perception import DEFAULT_THREADS, Perception
from robot_agent.probation import ProbationConfig, ProbationWatch
from robot_agent.records import Observation, PerceptionResult
from robot_agent.safety import ESTOP, HELP, STOP, output_problem
from robot_agent.shadow import ShadowJudge, ShadowThresholds
from robot_agent.updater.machine import Candidate, Check, Updater, UpdaterConfig, UpdateReport
from robot_agent.updater.wire import deploy_from_command, update_state_body

STEP_EVERY_S = 0.1  # the updater's step during a run: a transition is never urgent
STOP_STATES = (STOP, HELP, ESTOP)  # safety states the probation watch is told of


@dataclass
class LiveModels:
    """The models on live frames (module docstring). Thread-safe for one agent: the agent's
    perception calls ``perceiver``; the updater's callbacks swap the slots."""

    active: Perception
    shadow: tuple[Perception, ShadowJudge] | None = None
    probation: ProbationWatch | None = None
    odometer_m: float = 0.0  # the run's distance so far (``after_tick``)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _pending: list[PerceptionResult] = field(default_factory=list, repr=False)
    _updates_seen: int = field(default=0, repr=False)
    _safety_state: str = field(default="nominal", repr=False)

    def perceiver(self, agent_of: Callable[[], Agent | None]) -> FramePerceiver:
        """The agent's perceiver: the active model's observation; the candidate beside it
        while in shadow. ``agent_of`` gives the agent (made after its perceiver) whose EKF
        state, predicted to its last control step, is the prediction the candidate is
        compared with."""

        def run(frame: CameraFrame) -> Observation:
            with self._lock:
                active, shadow, watching = self.active, self.shadow, self.probation is not None
            t0 = time.perf_counter()
            result = active.predict(frame)
            active_ms = (time.perf_counter() - t0) * 1e3
            if shadow is not None:
                candidate, judge = shadow
                agent = agent_of()
                st = agent.estimator.state if agent is not None else None
                known = st is not None and st.initialised
                t1 = time.perf_counter()
                seen = candidate.predict(frame)
                judge.observe(
                    result,
                    seen,
                    st.heading_deg if known else None,  # type: ignore[union-attr]
                    st.distance_ratio if known else None,  # type: ignore[union-attr]
                    (time.perf_counter() - t1) * 1e3,
                    self.odometer_m,
                    active_latency_ms=active_ms,
                )
            if watching:
                with self._lock:
                    self._pending.append(result)
            return result.observation()

        return run

    def start_run(self, agent: Agent) -> None:
        """A new run's agent: its estimator's verdicts are counted from its first."""
        with self._lock:
            self._pending.clear()
            self._updates_seen = len(agent.updates)
            self._safety_state = "nominal"
        self.odometer_m = 0.0

    def after_tick(self, agent: Agent, distance_m: float, stamp_s: float) -> None:
        """After each control tick: the distance, and for a model on probation each new
        result with the estimator's verdict on it, and a change to a stopping safety state."""
        self.odometer_m = distance_m
        if self.probation is None:  # every control tick: nothing more to do unwatched
            return
        with self._lock:
            watch = self.probation
            results, self._pending = self._pending, []
        if watch is None:
            return
        updates = agent.updates
        for r in results:
            outcome = None
            values = (r.heading_deg, r.distance_ratio, r.sigma_heading_deg, r.sigma_ratio)
            # the agent fuses only valid results, in order: the next update is this one's
            if output_problem(*values) is None and self._updates_seen < len(updates):
                outcome = updates[self._updates_seen].outcome
                self._updates_seen += 1
            watch.observe_frame(r, outcome)
        watch.observe_distance(distance_m, stamp_s)
        rec = agent.last_record
        state = rec.decision.state if rec is not None else "nominal"
        if state != self._safety_state and state in STOP_STATES:
            watch.observe_safety_stop(stamp_s, state, list(rec.decision.reasons))  # type: ignore[union-attr]
        self._safety_state = state

    def set_shadow(self, shadow: tuple[Perception, ShadowJudge] | None) -> None:
        with self._lock:
            self.shadow = shadow

    def set_probation(self, watch: ProbationWatch | None) -> None:
        with self._lock:
            self.probation = watch

    def activate(self, make: Callable[[], Perception], version: str) -> None:
        """``version`` steers from the next frame on: the candidate already loaded in shadow
        when it is that version, else ``make()``; the shadow and probation slots empty."""
        with self._lock:
            shadow = self.shadow
        loaded = shadow is not None and shadow[0].version == version
        # made outside the lock: loading a model takes a while
        perception = shadow[0] if loaded else make()  # type: ignore[index]
        with self._lock:
            self.active, self.shadow, self.probation = perception, None, None

    def keep_checks_of(self, state: str | None) -> None:
        """Drop a check the updater's ``state`` has ended: it is fed no more."""
        with self._lock:
            if state not in ("shadow", "activating"):
                self.shadow = None
            if state != "probation":
                self.probation = None

    def intervention(self, stamp_s: float, cause: str) -> None:
        watch = self.probation
        if watch is not None:
            watch.observe_intervention(stamp_s, cause)


class FleetUpdater:
    """The ``Updater`` on a robot that reports to a fleet server (module docstring)."""

    def __init__(
        self,
        reporter: Any,  # robot_agent.fleet.FleetReporter (not imported: fleet imports this)
        root: Path,
        base_url: str,
        robot_key: str,
        trusted_keys: list[Path],
        first_package: Path,
        *,
        shadow: ShadowThresholds | None = None,
        probation: ProbationConfig | None = None,
        config: UpdaterConfig | None = None,
        threads: int = DEFAULT_THREADS,
        transport: Any = None,  # httpx transport (tests)
        geometry: CameraGeometry | None = None,  # the camera, for keypoint-family models
    ) -> None:
        self.reporter = reporter
        self._geometry = geometry
        self._shadow_thresholds = shadow or ShadowThresholds()
        self._probation_config = probation or ProbationConfig()
        self._threads = threads
        self._last_step_s = float("-inf")
        self.updater = Updater(
            root,
            base_url=base_url,
            robot_key=robot_key,
            trusted_keys=[load_public_key(k) for k in trusted_keys],
            report=self._report,
            run_active=lambda: reporter.run_id is not None,
            can_activate=lambda: reporter.run_id is None and not reporter.estopped,
            start_shadow=self._start_shadow,
            start_probation=self._start_probation,
            on_activate=self._on_activate,
            config=config,
            transport=transport,
        )
        active = self.updater.active()
        if active is None:
            self.updater.adopt(first_package)
            active = self.updater.active()
        assert active is not None
        self.live = LiveModels(Perception(active.package, threads, geometry))
        reporter.model_version = active.ref.version
        reporter.updater = self
        self.updater.rereport()  # the server learns where a deploy stood before a restart

    # -- the fleet's side --------------------------------------------------------------------

    def offer(self, cmd: Command) -> tuple[bool, str]:
        """A ``deploy_model`` command (the link's thread): handed to the updater."""
        try:
            deploy = deploy_from_command(DeployModelArgs.model_validate(cmd.args), cmd.id)
        except ValueError as exc:
            return False, f"bad deploy_model arguments: {exc}"
        self.updater.offer(deploy)
        # The server judges a robot that has never reported an updater state by its acks and
        # status alone (app/services/rollouts.py): a "done" while the old model runs reads as
        # an install rolled back, and the updater's own first report comes at its next step,
        # after the ack. So the "offered" goes into the outbox now, before the ack (one
        # outbox, kept in order). Seen in the fleet demo: a healthy canary failed so.
        first = self.updater.offered_report(deploy)
        if first is not None:
            self._report(first)
        generation = "" if deploy.generation is None else f" (generation {deploy.generation})"
        return True, f"offered {deploy.version} to the updater{generation}"

    def estop(self) -> None:
        """An e-stop: an activation under way is aborted (the active model stays)."""
        self.updater.abort_activation("e-stop")

    def step(self, force: bool = False) -> str | None:
        """One step of the updater, at most every STEP_EVERY_S unless ``force``."""
        now = time.monotonic()
        if not force and now - self._last_step_s < STEP_EVERY_S:
            return self.updater.state
        self._last_step_s = now
        state = self.updater.step()
        self.live.keep_checks_of(state)
        return state

    def close(self) -> None:
        self.updater.close()

    # -- the updater's callbacks -------------------------------------------------------------

    def _report(self, r: UpdateReport) -> None:
        self.reporter.send(update_state_body(r))

    def _start_shadow(self, cand: Candidate) -> Check:
        judge = ShadowJudge(self._shadow_thresholds)
        self.live.set_shadow((Perception(cand.package, self._threads, self._geometry), judge))
        return judge

    def _start_probation(self, cand: Candidate) -> Check:
        watch = ProbationWatch(self._probation_config, model_version=cand.ref.version)
        self.live.set_probation(watch)
        return watch

    def _on_activate(self, cand: Candidate) -> None:
        """The model that steers from the next frame on: the candidate (activation) or the
        previous one (a rollback); the shadow and probation slots are emptied."""
        self.live.activate(
            lambda: Perception(cand.package, self._threads, self._geometry), cand.ref.version
        )
        self.reporter.model_version = cand.ref.version
        # the server learns which model steers before the updater's next state (the outbox
        # keeps order): a run started from then on is recorded with the model that drives it
        self.reporter.status()
