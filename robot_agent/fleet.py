"""The agent's side of the fleet: its state as messages in the outbox, commands as actions.

``FleetReporter`` is stepped by the robot process (``robot_agent.robot.fleet_step``, on a
real robot and in the simulator's closed loop) once per control step: it samples telemetry at ``telemetry_hz`` and
status at ``status_hz`` into the outbox, reports interventions and the end of a run, and
turns commands from the server into what the loop must do next:

- ``start_run`` → ``take_run()`` hands the run's arguments (run id, field, row, speed, stage)
  to the loop; a second one while a run is on is rejected.
- ``estop`` → the agent's safety latch (``Agent.estop``) at the next step, and the run ends;
  ``reset_estop`` → ``Agent.reset_safety``.
- ``pause`` / ``resume`` hold the robot where it is; ``stop`` ends the run ("stopped").
- ``deploy_model`` goes to the robot's model updater (``updater``, a
  ``robot_agent.ota.FleetUpdater``), which reports its states as ``update_state`` messages;
  a robot without one rejects it, so a rollout counts it failed instead of waiting for ever.
  An e-stop aborts a model activation under way.
- ``answer_help`` answers the loop's ``ask_help``: while a help request is open the robot is
  held as in a pause (mode "help"); ``resume`` clears the hold and the safety latches (as a
  person's reset does), ``skip_row`` ends the run "completed" where it stands, ``stop_run``
  ends it "stopped". An answer to a request that is not open is rejected. The robot sends no
  intervention of its own for a request: the server records one from the answer (or, when
  the run ends unanswered, from the request), so each is counted once.

- ``capture_clip`` asks the robot's clip recorder (``clips``, a
  ``robot_agent.clips.tap.ClipTap``) to keep a clip now (trigger ``capture``: 10 s before,
  5 s after); a robot without one rejects it saying so, and so does one between runs (no
  frames are read then).

``event(name, detail, level)`` puts an ``EventBody`` into the outbox (the clip store reports
evicting a clip the server does not have this way).

The camera preview (``robot_agent.preview.PreviewFeed``, set as ``preview`` by the robot
process) is reached through ``preview_wanted`` and ``offer_frame``.

Every command is answered with ``done`` or ``rejected`` (and a reason) through the outbox.
"""

from __future__ import annotations

import math
import threading
import uuid
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from cropfollow.messages import (
    HELP_ANSWERS,
    INTERVENTION_CAUSES,
    MODE_OF_SAFETY,
    AnswerHelpArgs,
    Body,
    Command,
    CommandAckBody,
    EventBody,
    HelpAnswer,
    HelpRequestBody,
    InterventionBody,
    InterventionCause,
    RunEndedBody,
    StartRunArgs,
    StatusBody,
    TelemetryBody,
)
from robot_agent.link import Outbox
from robot_agent.records import state_sigmas

TELEMETRY_HZ = 5.0  # enough for a tablet's live plot; the full rate lives in the run log
STATUS_HZ = 1.0  # what the fleet view needs to show a robot online


@dataclass
class RunOrder:
    args: StartRunArgs
    command_id: str


@dataclass(frozen=True)
class HelpWait:
    """A help request the robot has sent and waits on."""

    help_id: str
    cause: InterventionCause
    distance_m: float
    accepts: tuple[HelpAnswer, ...]


ANSWER_DETAIL: dict[HelpAnswer, str] = {
    "resume": "resuming: back in the lane",
    "skip_row": "skipping the rest of the row: the run ends here",
    "stop_run": "stopping the run",
}


class FleetReporter:
    def __init__(
        self,
        outbox: Outbox,
        model_version: str | None,
        agent_version: str,
        telemetry_hz: float = TELEMETRY_HZ,
        status_hz: float = STATUS_HZ,
        battery_pct: float | None = None,
    ) -> None:
        self.outbox = outbox
        self.model_version, self.agent_version = model_version, agent_version
        self.telemetry_period_s, self.status_period_s = 1.0 / telemetry_hz, 1.0 / status_hz
        self.battery_pct = battery_pct
        self._lock = threading.Lock()
        self._orders: deque[RunOrder] = deque()
        self._paused = threading.Event()
        self._stop_reason: str | None = None
        self._estop_pending = False
        self._reset_pending = False
        self.estopped = False
        self.run_id: str | None = None
        self.mode = "idle"
        self._next_telemetry_s = self._next_status_s = float("-inf")
        self._on_wake: Any = None  # LinkClient.notify, when a link is attached
        self._help: HelpWait | None = None  # the request the robot waits on
        self._answers: dict[str, AnswerHelpArgs] = {}  # this run's answered requests
        self._help_reset: str | None = None  # a resume's note: reset safety at the next step
        self.preview: Any = None  # robot_agent.preview.PreviewFeed, set by the robot process
        self.updater: Any = None  # robot_agent.ota.FleetUpdater, when the robot has one
        self.clips: Any = None  # robot_agent.clips.tap.ClipTap, when the robot keeps clips

    def attach(self, notify: Any) -> None:
        self._on_wake = notify

    def _put(self, body: Body, age_s: float = 0.0) -> None:
        """Into the outbox, stamped with when its data was measured: ``age_s`` before now
        (DESIGN.md: every message carries the time of its measurement, not of sending)."""
        self.outbox.put(body, datetime.now(UTC) - timedelta(seconds=max(0.0, age_s)))
        if self._on_wake is not None:
            self._on_wake()

    def send(self, body: Body) -> None:
        """A message for the server, now (the updater's states)."""
        self._put(body)

    def event(self, name: str, detail: dict[str, Any], level: str = "info") -> None:
        """Something the server's operators should know (an ``EventBody``): a clip evicted
        before it was uploaded, one that could not be written."""
        self._put(EventBody(name=name, detail=detail, level=level))  # type: ignore[arg-type]

    # --- commands (called on the link's thread) ---
    def handle(self, cmd: Command) -> CommandAckBody:
        with self._lock:
            ok, detail = self._apply(cmd)
        return CommandAckBody(command_id=cmd.id, state="done" if ok else "rejected", detail=detail)

    def _apply(self, cmd: Command) -> tuple[bool, str]:
        if cmd.name == "start_run":
            if self.estopped:
                return False, "e-stopped: reset the e-stop first"
            if self.run_id is not None or self._orders:
                return False, f"already on run {self.run_id or self._orders[0].args.run_id}"
            try:
                args = StartRunArgs.model_validate(cmd.args)
            except ValueError as exc:
                return False, f"bad start_run arguments: {exc}"
            self._orders.append(RunOrder(args, cmd.id))
            return True, f"starting row {args.row}"
        if cmd.name == "estop":
            self._estop_pending, self.estopped = True, True
            self._paused.clear()
            self._help = None  # the run ends e-stopped; the server ends the request with it
            if self.updater is not None:
                self.updater.estop()  # a model activation under way is aborted
            return True, "e-stop latched"
        if cmd.name == "reset_estop":
            if not self.estopped:
                return True, "was not e-stopped"
            self._reset_pending, self.estopped = True, False
            return True, "e-stop reset"
        if cmd.name in ("pause", "resume", "stop"):
            if self.run_id is None:
                return False, "no run in progress"
            if cmd.name == "pause":
                self._paused.set()
            elif cmd.name == "resume":
                self._paused.clear()
                if self._help is not None:  # a pause's resume is no answer to the request
                    return True, f"resumed; still waiting on help request {self._help.help_id}"
            else:
                self._stop_reason = "stopped"
                self._paused.clear()
                self._help = None  # the run ends; the server ends the request with it
            return True, cmd.name
        if cmd.name == "answer_help":
            return self._answer(cmd)
        if cmd.name == "deploy_model":
            if self.updater is None:
                return False, "this robot runs no model updater; install the model by hand"
            return self.updater.offer(cmd)  # type: ignore[no-any-return]
        if cmd.name == "capture_clip":
            if self.clips is None:
                return False, (
                    "this robot keeps no clips: set [clips] folder (and enabled = true) in "
                    "its robot.toml (docs/robot.md, Clips)"
                )
            return self.clips.request_capture()  # type: ignore[no-any-return]
        return False, f"unknown command {cmd.name}"

    def _answer(self, cmd: Command) -> tuple[bool, str]:
        try:
            args = AnswerHelpArgs.model_validate(cmd.args)
        except ValueError as exc:
            return False, f"bad answer_help arguments: {exc}"
        wait = self._help
        if wait is None or wait.help_id != args.help_id:
            waiting = f"the open one is {wait.help_id}" if wait else "none is open"
            return False, f"no open help request {args.help_id} ({waiting})"
        if args.answer not in wait.accepts:
            return False, f"{args.answer} is not accepted here; one of {', '.join(wait.accepts)}"
        self._help = None
        self._answers[args.help_id] = args
        if args.answer == "resume":
            self._help_reset = args.note or "resume"
            self.mode = "running"  # until the next step reads the safety state
        else:
            self._stop_reason = "completed" if args.answer == "skip_row" else "stopped"
            self._paused.clear()
        return True, ANSWER_DETAIL[args.answer]

    # --- the loop's side ---
    def ask_help(
        self,
        distance_m: float,
        cause: InterventionCause,
        reason: str,
        accepts: tuple[HelpAnswer, ...] = HELP_ANSWERS,
    ) -> str:
        """Ask a person for help and hold the robot (``paused()`` is true, mode "help") until
        an ``answer_help`` names the returned help id, or the run is stopped or e-stopped.
        ``help_answer(help_id)`` then says what the person answered (None: no answer)."""
        if cause not in INTERVENTION_CAUSES:
            raise ValueError(
                f"unknown help cause {cause!r}: one of {', '.join(INTERVENTION_CAUSES)}"
            )
        bad = [a for a in accepts if a not in HELP_ANSWERS]
        if bad or not accepts:
            raise ValueError(
                f"accepts must be some of {', '.join(HELP_ANSWERS)}, got {list(accepts)}"
            )
        with self._lock:
            if self.run_id is None:
                raise ValueError("no run in progress: a robot asks for help only on a run")
            if self._help is not None:
                raise ValueError(
                    f"already waiting on help request {self._help.help_id}: one at a time"
                )
            body = HelpRequestBody(
                run_id=self.run_id,
                help_id=uuid.uuid4().hex,
                distance_along_row_m=max(0.0, distance_m),
                cause=cause,
                reason=reason,
                accepts=list(accepts),
            )
            self._help = HelpWait(body.help_id, cause, body.distance_along_row_m, tuple(accepts))
            self.mode = "help"
        self._put(body)
        return body.help_id

    def waiting_for_help(self) -> bool:
        """True while a help request of this robot is open (no answer, run not ended)."""
        with self._lock:
            return self._help is not None

    def help_answer(self, help_id: str) -> AnswerHelpArgs | None:
        """The person's answer to ``help_id`` (this run's), or None if it has none (still
        open, or the run was stopped or e-stopped first)."""
        with self._lock:
            return self._answers.get(help_id)

    def preview_wanted(self, now_s: float) -> bool:
        """Whether a watching tablet wants a camera frame now (never without a feed)."""
        return False if self.preview is None else bool(self.preview.wanted(now_s))

    def offer_frame(self, frame_bgr: Any, now_s: float) -> None:
        """Offer the camera's current frame (BGR) to the preview feed, if there is one."""
        if self.preview is not None:
            self.preview.offer(frame_bgr, now_s)

    def take_run(self) -> RunOrder | None:
        with self._lock:
            if not self._orders:
                return None
            order = self._orders.popleft()
            self.run_id, self.mode = order.args.run_id, "running"
            self._stop_reason = None
        return order

    def step(self, now_s: float, agent: Any, distance_m: float) -> str | None:
        """Once per control step; returns why the run must end now, or None to go on."""
        with self._lock:
            if self._estop_pending:
                agent.estop("e-stop from the fleet server")
                self._estop_pending = False
                self._stop_reason = "estop"
            if self._reset_pending:
                agent.reset_safety("e-stop reset from the fleet server")
                self._reset_pending = False
            if self._help_reset is not None:  # what a person's reset does after helping
                agent.reset_safety(f"help answered: resume ({self._help_reset})")
                self._help_reset = None
            reason = self._stop_reason
            helping = self._help is not None
        rec = getattr(agent, "last_record", None)
        if helping:
            self.mode = "help"
        elif self._paused.is_set():
            self.mode = "paused"
        elif rec is not None:
            self.mode = MODE_OF_SAFETY[rec.decision.state]
        if now_s >= self._next_telemetry_s and rec is not None:
            self._next_telemetry_s = now_s + self.telemetry_period_s
            st = rec.state
            sigma_heading_deg, sigma_ratio = state_sigmas(st)
            measured = rec.measured_yaw_rate_radps
            self._put(
                TelemetryBody(
                    run_id=self.run_id,
                    distance_along_row_m=max(0.0, distance_m),
                    speed_mps=rec.speed_mps,
                    heading_deg=st.heading_deg,
                    distance_ratio=st.distance_ratio,
                    sigma_heading_deg=sigma_heading_deg if st.initialised else None,
                    sigma_ratio=sigma_ratio if st.initialised else None,
                    yaw_rate_dps=None if measured is None else math.degrees(measured),
                    safety=rec.decision.state,
                ),
                age_s=now_s - rec.stamp_s,
            )
        if now_s >= self._next_status_s:
            self._next_status_s = now_s + self.status_period_s
            self.status(distance_m)
        return reason

    def paused(self) -> bool:
        """True while a pause or an open help request holds the robot (the loop keeps it
        still and asks again)."""
        return self._paused.is_set() or self._help is not None

    def status(self, distance_m: float | None = None) -> None:
        self._put(
            StatusBody(
                mode="estop" if self.estopped else self.mode,
                run_id=self.run_id,
                distance_along_row_m=None if distance_m is None else max(0.0, distance_m),
                battery_pct=self.battery_pct,
                estop=self.estopped,
                model_version=self.model_version,
                agent_version=self.agent_version,
                outbox_depth=self.outbox.depth(),
            )
        )

    def intervention(self, distance_m: float, cause: InterventionCause, note: str = "") -> None:
        if cause not in INTERVENTION_CAUSES:
            raise ValueError(
                f"unknown intervention cause {cause!r}: one of {', '.join(INTERVENTION_CAUSES)}"
            )
        if self.run_id is None:
            return
        self._put(
            InterventionBody(
                run_id=self.run_id,
                distance_along_row_m=max(0.0, distance_m),
                cause=cause,
                note=note or cause,
            )
        )

    def end_run(self, distance_m: float, reason: str) -> None:
        if self.run_id is None:
            return
        self._put(
            RunEndedBody(
                run_id=self.run_id, distance_driven_m=max(0.0, distance_m), end_reason=reason
            )
        )  # type: ignore[arg-type]
        with self._lock:
            self.run_id, self.mode, self._stop_reason = None, "idle", None
            self._paused.clear()
            self._help, self._help_reset = None, None
            self._answers.clear()
        self.status()
