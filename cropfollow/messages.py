"""The wire types between a robot and the fleet server (DESIGN.md, "The fleet server").

Versioned and append-only: a field may be added (with a default) but never renamed, retyped
or removed, so an agent of an older release keeps talking to a newer server. ``PROTOCOL``
is raised only for a change that breaks that rule; the server refuses a hello whose
protocol it does not speak, with a message that says which it does.

Up (robot → server), over the WebSocket or the HTTP backlog endpoint:
    Hello, then Batch frames of Envelopes, each with a per-robot sequence number (1, 2, …).
Down (server → robot):
    Welcome (the highest sequence already stored), Ack (stored up to seq), Command, Error.

Delivery is at least once from the robot's outbox; the server stores each sequence number
once, so a resent batch is acknowledged again but never stored twice.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, TypeAdapter

PROTOCOL = 1
MAX_BATCH = 1000  # envelopes per batch: bounds one transaction and one WebSocket frame
# The largest WebSocket frame either end accepts (uvicorn's ws_max_size, websockets' max_size).
# A batch of MAX_BATCH envelopes is ~0.3 MB of telemetry (~300 bytes of JSON each) and ~2.3 MB
# if every one carried a 2,000-character note; 8 MiB bounds a frame's memory with room above.
MAX_FRAME_BYTES = 8 * 1024 * 1024

RobotMode = Literal["idle", "running", "paused", "slow", "stopped", "help", "estop", "updating"]
CommandName = Literal[
    "start_run", "pause", "resume", "stop", "estop", "reset_estop", "deploy_model"
]
InterventionCause = Literal[
    "stalk_contact", "lane_departure", "stalled", "operator", "safety_help", "other"
]
INTERVENTION_CAUSES: tuple[InterventionCause, ...] = get_args(InterventionCause)
# The onboard safety supervisor's states, least to most severe (robot_agent.safety).
SafetyState = Literal["nominal", "slow", "stop", "help", "estop"]
SAFETY_STATES: tuple[SafetyState, ...] = get_args(SafetyState)
# What the fleet view shows for a driving robot in each safety state.
MODE_OF_SAFETY: dict[SafetyState, RobotMode] = {
    "nominal": "running",
    "slow": "slow",
    "stop": "stopped",
    "help": "help",
    "estop": "estop",
}
# The row-following systems: the camera model, the LiDAR baseline, and the simulator's
# perfect-perception reference.
System = Literal["cropfollow", "lidar", "oracle"]
SYSTEMS: tuple[System, ...] = get_args(System)


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StatusBody(_Wire):
    """The robot's state now; the server keeps the latest as the robot's last status."""

    kind: Literal["status"] = "status"
    mode: RobotMode
    run_id: str | None = None
    distance_along_row_m: float | None = Field(default=None, ge=0)
    battery_pct: float | None = Field(default=None, ge=0, le=100)
    estop: bool = False
    model_version: str | None = None
    target_model_version: str | None = None
    model_healthy: bool = True  # False when the loaded model faulted (the updater rolls back)
    agent_version: str = ""
    outbox_depth: int = Field(default=0, ge=0)


class TelemetryBody(_Wire):
    """One sample of the agent loop (typically 1–20 Hz)."""

    kind: Literal["telemetry"] = "telemetry"
    run_id: str | None = None
    distance_along_row_m: float | None = Field(default=None, ge=0)
    speed_mps: float | None = None
    heading_deg: float | None = None
    distance_ratio: float | None = None
    sigma_heading_deg: float | None = Field(default=None, ge=0)
    sigma_ratio: float | None = Field(default=None, ge=0)
    yaw_rate_dps: float | None = None
    safety: str | None = None


class InterventionBody(_Wire):
    """A person had to take over (or the robot asked for help and stood still)."""

    kind: Literal["intervention"] = "intervention"
    run_id: str
    distance_along_row_m: float = Field(ge=0)
    cause: InterventionCause
    note: str = Field(default="", max_length=2000)


class RunEndedBody(_Wire):
    kind: Literal["run_ended"] = "run_ended"
    run_id: str
    distance_driven_m: float = Field(ge=0)
    end_reason: Literal["completed", "stopped", "estop", "help", "fault"]


class EventBody(_Wire):
    kind: Literal["event"] = "event"
    level: Literal["info", "warning", "error"] = "info"
    name: str = Field(min_length=1, max_length=200)
    detail: dict[str, Any] = Field(default_factory=dict)


class CommandAckBody(_Wire):
    """The robot's answer to a command: received (it has it), then done / failed / rejected."""

    kind: Literal["command_ack"] = "command_ack"
    command_id: str
    state: Literal["received", "done", "failed", "rejected"]
    detail: str = Field(default="", max_length=2000)


Body = Annotated[
    StatusBody | TelemetryBody | InterventionBody | RunEndedBody | EventBody | CommandAckBody,
    Field(discriminator="kind"),
]


class Envelope(_Wire):
    seq: int = Field(ge=1, description="per-robot sequence number, from 1, never reused")
    time_utc: AwareDatetime
    body: Body


# An outbox's id: random, made with the robot's outbox file (robot_agent.link.Outbox), so a
# new outbox (a reflash, a new SD card) is a new sequence on the server rather than a run of
# duplicates of the old one's numbers. Absent: the robot's legacy outbox (older agents).
OUTBOX_ID_PATTERN = r"^[A-Za-z0-9_-]{8,64}$"
OutboxId = Annotated[
    str,
    Field(
        pattern=OUTBOX_ID_PATTERN,
        description="the sending outbox's id: sequence numbers are counted per outbox",
    ),
]


class Hello(_Wire):
    type: Literal["hello"] = "hello"
    protocol: int
    agent_version: str = ""
    outbox_id: OutboxId | None = None  # added in protocol 1: absent means the legacy outbox


class Batch(_Wire):
    type: Literal["batch"] = "batch"
    messages: list[Envelope] = Field(min_length=1, max_length=MAX_BATCH)
    # over HTTP, the outbox the messages come from; on a link, the hello's (or the same)
    outbox_id: OutboxId | None = None


class Welcome(_Wire):
    type: Literal["welcome"] = "welcome"
    protocol: int = PROTOCOL
    robot_id: int
    stored_seq: int = Field(
        description="every message of this robot's outbox (the hello's outbox_id) up to this "
        "sequence number is stored"
    )


class Ack(_Wire):
    type: Literal["ack"] = "ack"
    up_to_seq: int = Field(
        description="every message of this robot up to this seq is stored: drop them from the "
        "outbox (below the batch's highest seq if an earlier one is still missing)"
    )
    stored: int = Field(description="how many of the batch were new")
    duplicates: int


class RunSpec(_Wire):
    """What a run is to do: the body of an operator's request to start one, and (with the
    run's id) the ``start_run`` command's arguments."""

    field_id: int
    row: str = Field(min_length=1, max_length=100)
    speed_mps: float = Field(gt=0, le=2.0)
    growth_stage: Literal["early", "late"]
    system: System = "cropfollow"


class StartRunArgs(RunSpec):
    run_id: str


class DeployModelArgs(_Wire):
    version: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=1)
    url: str  # relative to the server, e.g. /api/v1/models/sim-0.2/download
    rollout_id: int | None = None


class Command(_Wire):
    type: Literal["command"] = "command"
    id: str
    name: CommandName
    args: dict[str, Any] = Field(default_factory=dict)
    issued_utc: AwareDatetime


class LinkError(_Wire):
    type: Literal["error"] = "error"
    message: str


UpFrame = Annotated[Hello | Batch, Field(discriminator="type")]
DownFrame = Annotated[Welcome | Ack | Command | LinkError, Field(discriminator="type")]


def up_adapter() -> TypeAdapter[Hello | Batch]:
    return TypeAdapter(UpFrame)


def down_adapter() -> TypeAdapter[Welcome | Ack | Command | LinkError]:
    return TypeAdapter(DownFrame)
