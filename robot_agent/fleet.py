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
- ``deploy_model`` is rejected: the over-the-air updater is not part of this agent yet, and
  saying so lets a rollout count the robot as failed instead of waiting for ever.

Every command is answered with ``done`` or ``rejected`` (and a reason) through the outbox.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from cropfollow.messages import (
    INTERVENTION_CAUSES,
    MODE_OF_SAFETY,
    Body,
    Command,
    CommandAckBody,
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

    def attach(self, notify: Any) -> None:
        self._on_wake = notify

    def _put(self, body: Body, age_s: float = 0.0) -> None:
        """Into the outbox, stamped with when its data was measured: ``age_s`` before now
        (DESIGN.md: every message carries the time of its measurement, not of sending)."""
        self.outbox.put(body, datetime.now(UTC) - timedelta(seconds=max(0.0, age_s)))
        if self._on_wake is not None:
            self._on_wake()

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
            else:
                self._stop_reason = "stopped"
                self._paused.clear()
            return True, cmd.name
        if cmd.name == "deploy_model":
            return False, "this agent has no over-the-air updater yet; install the model by hand"
        return False, f"unknown command {cmd.name}"

    # --- the loop's side ---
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
            reason = self._stop_reason
        rec = getattr(agent, "last_record", None)
        if self._paused.is_set():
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
        """True while a pause holds the robot (the loop keeps it still and asks again)."""
        return self._paused.is_set()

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
        self.status()
