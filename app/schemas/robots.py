"""Robots, their telemetry, the commands sent to them and the events they report."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from app.schemas.base import RequestBody
from cropfollow.messages import (
    MAX_TEXT_CHARS,
    AnswerHelpArgs,
    CommandName,
    DeployModelArgs,
    RobotMode,
    StartRunArgs,
    TelemetryBody,
    Version,
)

Liveness = Literal["online", "stale", "offline"]
# queued → sent → received → done | failed | rejected; cancelled before delivery. The robot
# reports the last four (cropfollow.messages.CommandAckBody); the server sets the others.
CommandState = Literal["queued", "sent", "received", "done", "failed", "rejected", "cancelled"]


class RobotCreate(RequestBody):
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")


class RobotUpdate(RequestBody):
    disabled: bool


class RobotRun(BaseModel):
    """The run a robot is on (not yet ended), as the fleet screen's card shows it."""

    id: str
    field_id: int
    field_name: str
    row: str
    growth_stage: str
    speed_mps: float = Field(description="the speed the run was started at")
    started_utc: str


class RobotPublic(BaseModel):
    """A robot and its last status (null until it first reports)."""

    id: int
    name: str
    disabled: bool
    created_utc: str
    last_seen_utc: str | None
    link: Liveness = Field(description="online: linked now or heard within stale_after_s")
    stored_seq: int = Field(description="every message of this robot up to here is stored")
    mode: RobotMode | None
    run_id: str | None
    distance_along_row_m: float | None
    battery_pct: float | None
    estop: bool
    model_version: str | None
    target_model_version: str | None
    model_healthy: bool
    agent_version: str | None
    outbox_depth: int | None
    run: RobotRun | None = Field(
        default=None, description="the run it is on (started and not yet ended), if any"
    )


class RobotCreated(RobotPublic):
    key: str = Field(description="the robot's key, shown this once: put it on the robot now")


class RobotKey(BaseModel):
    id: int
    name: str
    key: str = Field(description="the new key, shown this once; the old one no longer works")


def _telemetry_fields() -> dict[str, Any]:
    """The wire type's fields (less its ``kind`` tag), so a field added there appears here."""
    return {
        name: (field.annotation, field)
        for name, field in TelemetryBody.model_fields.items()
        if name != "kind"
    }


TelemetrySample = create_model(
    "TelemetrySample",
    __doc__="One telemetry sample of a robot, as stored: the wire fields and when it was measured.",
    robot_id=(int, ...),
    seq=(int, Field(description="the robot's sequence number of this message")),
    time_utc=(str, Field(description="when the robot measured it")),
    **_telemetry_fields(),
)
TelemetryPublic = create_model(
    "TelemetryPublic", __base__=TelemetrySample, __doc__="A stored telemetry row.", id=(int, ...)
)


# What an operator may send with POST /robots/{robot_id}/commands; start_run has its own
# route (POST /robots/{robot_id}/runs), which records the run.
OperatorCommand = Literal["pause", "resume", "stop", "estop", "reset_estop"]


class CommandCreate(RequestBody):
    name: OperatorCommand | Literal["deploy_model"]
    version: Version | None = Field(
        default=None, description="deploy_model only: the model version"
    )
    reason: str = Field(
        default="",
        max_length=MAX_TEXT_CHARS,
        description="why (a stop, a pause): kept in the audit log with the command",
    )


class NoArgs(BaseModel):
    """The arguments of a command that takes none."""

    model_config = ConfigDict(extra="forbid")


class CommandPublic(BaseModel):
    id: str
    robot_id: int
    name: CommandName
    args: StartRunArgs | DeployModelArgs | AnswerHelpArgs | NoArgs
    state: CommandState
    detail: str = Field(description="the robot's answer (or why the command was cancelled)")
    issued_by: str
    created_utc: str
    updated_utc: str


class EventPublic(BaseModel):
    """Something a robot reported (a boot, a fault), or a message the server kept for it."""

    id: int
    robot_id: int | None
    time_utc: str
    level: Literal["info", "warning", "error"]
    name: str
    detail: str = Field(description="the event's detail object as JSON text")
