"""The wire types between a robot and the fleet server (DESIGN.md, "The fleet server").

Versioned and append-only: a field may be added (with a default) but never renamed, retyped
or removed, so an agent of an older release keeps talking to a newer server. ``PROTOCOL``
is raised only for a change that breaks that rule; the server refuses a hello whose
protocol it does not speak, with a message that says which it does.

Up (robot → server), over the WebSocket or the HTTP backlog endpoint:
    Hello, then Batch frames of Envelopes, each with a per-robot sequence number (1, 2, …).
Down (server → robot):
    Welcome (the highest sequence already stored), Ack (stored up to seq), Command, Error.
Camera previews (added in protocol 1, appended): while a tablet watches a robot the server
sends PreviewLease frames; the robot answers with Preview frames (a small JPEG), one at a time,
each acknowledged by a PreviewAck. Previews never enter the durable outbox: one that cannot go
now is dropped.

Model updates (added in protocol 1, appended): a ``deploy_model`` command's arguments carry the
deploy's ``generation`` (increasing per robot: only the newest may activate) and ``rollback``
(an explicit return to an older version); the robot's updater reports each state it reaches as
an ``UpdateStateBody`` through the outbox, and again on reconnect.

Delivery is at least once from the robot's outbox; the server stores each sequence number
once, so a resent batch is acknowledged again but never stored twice.
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any, Literal, get_args

from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    model_validator,
)

PROTOCOL = 1
MAX_BATCH = 1000  # envelopes per batch: bounds one transaction and one WebSocket frame
# The largest envelope as the robot writes it (compact JSON): the field bounds below make the
# worst ~15 KB (an update_state with a 2,000-character detail, two 200-character versions and
# a 100-character id, all of characters JSON escapes as \uXXXX, 6 bytes each; an event with an
# 8 KiB detail is ~13 KB); tested in test_messages.py and test_messages_updates.py.
MAX_ENVELOPE_BYTES = 16 * 1024
# The largest batch, so the largest WebSocket frame either end accepts (uvicorn's
# ws_max_size, websockets' max_size) and the backlog route's body limit: MAX_BATCH of the
# largest envelopes and the batch's own keys. Telemetry is ~300 bytes an envelope, ~0.3 MB
# a full batch; this bounds a frame's memory at ~16 MiB whatever a robot sends.
MAX_BATCH_BYTES = MAX_BATCH * MAX_ENVELOPE_BYTES + 1024
MAX_FRAME_BYTES = MAX_BATCH_BYTES

# Bounds on every string and object a robot sends, so that what is stored and shown (GET
# /robots, the stream) stays small whatever a robot sends. Generous for real use:
# A distance along a row or driven in a run: 1,000 km, ten days at the TerraSentia-class
# drive's 1.2 m/s top speed (robot_agent.robot_config.MAX_SPEED_MPS); keeps sums over runs
# finite (1e308 twice is infinity) and far above any real row (a mile-long field is 1.6 km).
MAX_DISTANCE_M = 1.0e6
MAX_INT64 = 2**63 - 1  # SQLite's INTEGER is a signed 64-bit number (sqlite.org/datatype3.html)
MAX_ID_CHARS = 100  # ids the server makes are 32 hex digits (uuid4().hex); room for others
MAX_LABEL_CHARS = 200  # a version string, an event name, a safety state, a mode: one line
MAX_TEXT_CHARS = 2000  # a person's note or a command's answer: a paragraph
# An event's detail or a command's args, as compact JSON: a stack trace's last frames or a
# deploy's URL and checksum fit in a few KiB. This bounds one stored row (and so each item of
# GET /events) to 8 KiB, where one event could carry a whole 8 MiB frame before.
MAX_OBJECT_BYTES = 8 * 1024
# A model version names a file and a URL path segment (/models/{version}/download) and goes
# into log lines: letters, digits and . _ + - only (no "/", spaces or control characters),
# starting with a letter or digit, no "..", at most 64 characters (semver's 1.2.3-rc.1+b5 fits).
VERSION_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,63}$"
_VERSION_RE = re.compile(VERSION_PATTERN)


def check_version(version: str) -> str:
    """``version`` if it is a safe model version; ValueError saying what it may be if not."""
    if not _VERSION_RE.fullmatch(version) or ".." in version:
        raise ValueError(
            f"model version {version[:80]!r} is not allowed: use 1 to 64 letters, digits and "
            "'.', '_', '+', '-', starting with a letter or digit, without '..' (e.g. sim-0.2)"
        )
    return version


def json_object_within(value: dict[str, Any], max_bytes: int) -> dict[str, Any]:
    """``value`` if its JSON is at most ``max_bytes`` and holds no NaN or infinity (an
    ``Any`` value escapes ``allow_inf_nan``; browsers' JSON.parse refuses ``Infinity``);
    ValueError saying which if not."""
    try:
        size = len(json.dumps(value, allow_nan=False, separators=(",", ":")).encode())
    except ValueError as exc:
        raise ValueError(f"must not hold NaN or infinity ({exc})") from None
    except (TypeError, RecursionError) as exc:
        raise ValueError(f"must be plain JSON ({type(exc).__name__})") from None
    if size > max_bytes:
        raise ValueError(f"is {size} bytes of JSON; at most {max_bytes} (send less, or a summary)")
    return value


def _small_json_object(value: dict[str, Any]) -> dict[str, Any]:
    return json_object_within(value, MAX_OBJECT_BYTES)


Id = Annotated[str, Field(max_length=MAX_ID_CHARS)]
Label = Annotated[str, Field(max_length=MAX_LABEL_CHARS)]
Version = Annotated[
    str,
    AfterValidator(check_version),
    Field(
        max_length=64,
        json_schema_extra={"pattern": VERSION_PATTERN},
        description="letters, digits and . _ + - (no '..'), up to 64 characters",
    ),
]
JsonObject = Annotated[dict[str, Any], AfterValidator(_small_json_object)]

RobotMode = Literal["idle", "running", "paused", "slow", "stopped", "help", "estop", "updating"]
CommandName = Literal[
    "start_run",
    "pause",
    "resume",
    "stop",
    "estop",
    "reset_estop",
    "deploy_model",
    "answer_help",  # appended: a person's answer to a HelpRequestBody (AnswerHelpArgs)
    "capture_clip",  # appended: keep a clip now, trigger "capture" (no arguments; docs/flywheel.md)
]
InterventionCause = Literal[
    "stalk_contact", "lane_departure", "stalled", "operator", "safety_help", "other"
]
INTERVENTION_CAUSES: tuple[InterventionCause, ...] = get_args(InterventionCause)
# What a person may answer a robot that asks for help: put it back in the lane and go on, give
# up the rest of this row (the run ends, completed as far as it got), or stop the run.
HelpAnswer = Literal["resume", "skip_row", "stop_run"]
HELP_ANSWERS: tuple[HelpAnswer, ...] = get_args(HelpAnswer)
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


# The robot's model updater's states (DESIGN.md, "Model packages and OTA"), defined here once:
# the robot's updater journals them (robot_agent.ota_types re-exports them) and the server's
# rollouts read them off the wire.
UpdateState = Literal[
    "offered",
    "deferred",  # a run is active: the deploy waits for it to end
    "downloading",
    "downloaded",
    "verifying",
    "staged",
    "self_test",
    "shadow",
    "activating",
    "probation",
    "committed",
    "failed",
    "rolled_back",
    "cancelled",
]
UPDATE_STATES: tuple[UpdateState, ...] = get_args(UpdateState)
# The states a deploy ends in; every other state is in progress.
FINAL_UPDATE_STATES: frozenset[UpdateState] = frozenset(
    {"committed", "failed", "rolled_back", "cancelled"}
)


class _Wire(BaseModel):
    # NaN and infinity are refused: SQLite stores them, metres per intervention turns null,
    # and JSON (RFC 8259) has no such numbers, so a tablet's JSON.parse would fail.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class StatusBody(_Wire):
    """The robot's state now; the server keeps the latest as the robot's last status."""

    kind: Literal["status"] = "status"
    mode: RobotMode
    run_id: Id | None = None
    distance_along_row_m: float | None = Field(default=None, ge=0, le=MAX_DISTANCE_M)
    battery_pct: float | None = Field(default=None, ge=0, le=100)
    estop: bool = False
    # Labels, not Versions: a robot reports what it runs, even a package made before
    # versions had a pattern; the server shows it and never makes a path of it.
    model_version: Label | None = None
    target_model_version: Label | None = None
    model_healthy: bool = True  # False when the loaded model faulted (the updater rolls back)
    agent_version: Label = ""
    outbox_depth: int = Field(default=0, ge=0, le=MAX_INT64)


class TelemetryBody(_Wire):
    """One sample of the agent loop (typically 1–20 Hz)."""

    kind: Literal["telemetry"] = "telemetry"
    run_id: Id | None = None
    distance_along_row_m: float | None = Field(default=None, ge=0, le=MAX_DISTANCE_M)
    speed_mps: float | None = None
    heading_deg: float | None = None
    distance_ratio: float | None = None
    sigma_heading_deg: float | None = Field(default=None, ge=0)
    sigma_ratio: float | None = Field(default=None, ge=0)
    yaw_rate_dps: float | None = None
    safety: Label | None = None


class InterventionBody(_Wire):
    """A person had to take over (or the robot asked for help and stood still)."""

    kind: Literal["intervention"] = "intervention"
    run_id: Id
    distance_along_row_m: float = Field(ge=0, le=MAX_DISTANCE_M)
    cause: InterventionCause
    note: str = Field(default="", max_length=MAX_TEXT_CHARS)


class HelpRequestBody(_Wire):
    """The robot has stopped and asks a person for help; it stands still until an
    ``answer_help`` command names this ``help_id`` (or the run is stopped or e-stopped). The
    server keeps it as a help request and, once answered, as an intervention with the
    person's note."""

    kind: Literal["help_request"] = "help_request"
    run_id: Id
    help_id: Id  # the robot's own id for this request (uuid4().hex): the answer names it
    distance_along_row_m: float = Field(ge=0, le=MAX_DISTANCE_M)
    cause: InterventionCause
    reason: str = Field(min_length=1, max_length=MAX_TEXT_CHARS)  # for the person, one line
    accepts: list[HelpAnswer] = Field(default_factory=lambda: list(HELP_ANSWERS), min_length=1)


class RunEndedBody(_Wire):
    kind: Literal["run_ended"] = "run_ended"
    run_id: Id
    distance_driven_m: float = Field(ge=0, le=MAX_DISTANCE_M)
    end_reason: Literal["completed", "stopped", "estop", "help", "fault"]


class EventBody(_Wire):
    kind: Literal["event"] = "event"
    level: Literal["info", "warning", "error"] = "info"
    name: str = Field(min_length=1, max_length=MAX_LABEL_CHARS)
    detail: JsonObject = Field(default_factory=dict)


class CommandAckBody(_Wire):
    """The robot's answer to a command: received (it has it), then done / failed / rejected."""

    kind: Literal["command_ack"] = "command_ack"
    command_id: Id
    state: Literal["received", "done", "failed", "rejected"]
    detail: str = Field(default="", max_length=MAX_TEXT_CHARS)


class UpdateStateBody(_Wire):
    """A state the robot's model updater reached for one deploy (appended in protocol 1):
    sent at each change and again on reconnect; the server keeps the latest per robot, and a
    rollout reads it for the robot's part in that rollout (``rollout_id``, ``generation``).

    ``version`` is the version being deployed; ``detail`` says why for failed, rolled_back
    and cancelled (shown verbatim to the operator) and what is happening otherwise."""

    kind: Literal["update_state"] = "update_state"
    # a Label, as StatusBody's model_version: the robot reports what it was sent
    version: Label = Field(min_length=1)
    state: UpdateState
    rollout_id: int | None = Field(default=None, ge=1, le=MAX_INT64)
    generation: int | None = Field(
        default=None, ge=1, le=MAX_INT64, description="the deploy_model's generation, echoed"
    )
    command_id: Id | None = None  # the deploy_model command this deploy came by
    detail: str = Field(default="", max_length=MAX_TEXT_CHARS)
    bytes_done: int | None = Field(default=None, ge=0, le=MAX_INT64)  # downloading: so far
    bytes_total: int | None = Field(default=None, ge=0, le=MAX_INT64)  # the package's size
    # the model active when this deploy began: what a rollback or a failed probation returns to
    previous_version: Label | None = None
    rollback: bool = False  # the deploy was an explicit rollback (DeployModelArgs.rollback)

    @model_validator(mode="after")
    def _bytes_within_total(self) -> UpdateStateBody:
        if (
            self.bytes_done is not None
            and self.bytes_total is not None
            and self.bytes_done > self.bytes_total
        ):
            raise ValueError(
                f"bytes_done ({self.bytes_done}) is more than bytes_total ({self.bytes_total}): "
                "report the bytes downloaded so far of the package's size"
            )
        return self


Body = Annotated[
    StatusBody
    | TelemetryBody
    | InterventionBody
    | RunEndedBody
    | EventBody
    | CommandAckBody
    | HelpRequestBody
    | UpdateStateBody,
    Field(discriminator="kind"),
]


class Envelope(_Wire):
    seq: int = Field(
        ge=1, le=MAX_INT64, description="per-robot sequence number, from 1, never reused"
    )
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
    agent_version: Label = ""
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

    field_id: int = Field(le=MAX_INT64)
    row: str = Field(min_length=1, max_length=100)
    speed_mps: float = Field(gt=0, le=2.0)
    growth_stage: Literal["early", "late"]
    system: System = "cropfollow"


class StartRunArgs(RunSpec):
    run_id: Id


class DeployModelArgs(_Wire):
    version: Version
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=1, le=MAX_INT64)
    url: str = Field(max_length=MAX_TEXT_CHARS)  # relative: /api/v1/models/sim-0.2/download
    rollout_id: int | None = None
    # appended: the deploy's generation, increasing per robot (the server counts them); only
    # the newest may activate and an older one still in progress is cancelled. None: a server
    # of before generations (the robot orders those by arrival).
    generation: int | None = Field(default=None, ge=1, le=MAX_INT64)
    # appended: an explicit rollback, the one case where a version older than the active one
    # may be installed
    rollback: bool = False


class AnswerHelpArgs(_Wire):
    """The ``answer_help`` command's arguments."""

    help_id: Id
    answer: HelpAnswer
    note: str = Field(default="", max_length=MAX_TEXT_CHARS)


class Command(_Wire):
    type: Literal["command"] = "command"
    id: Id
    name: CommandName
    args: JsonObject = Field(default_factory=dict)
    issued_utc: AwareDatetime


class LinkError(_Wire):
    type: Literal["error"] = "error"
    message: str


# A preview's bound: room for a busy 320x240 frame (sensor noise compresses badly), and small
# beside a batch (MAX_BATCH_BYTES) so it never holds the link long.
PREVIEW_MAX_JPEG_BYTES = 96 * 1024
PREVIEW_MAX_HZ = 2.0  # the most a lease asks for: a picture for a person, not a video
PREVIEW_LEASE_MAX_S = 30.0


class PreviewLease(_Wire):
    """Server → robot: send camera previews for ``ttl_s`` from now (0: stop now), at most
    ``max_hz``. Renewed while a tablet watches; it lapses on its own."""

    type: Literal["preview_lease"] = "preview_lease"
    ttl_s: float = Field(ge=0, le=PREVIEW_LEASE_MAX_S)
    max_hz: float = Field(default=1.0, gt=0, le=PREVIEW_MAX_HZ)


class Preview(_Wire):
    """Robot → server: the current camera frame as a small JPEG (base64). Not in the outbox."""

    type: Literal["preview"] = "preview"
    seq: int = Field(ge=1, le=MAX_INT64, description="per link, from 1")
    time_utc: AwareDatetime  # when the frame was taken
    width: int = Field(ge=1, le=4096)
    height: int = Field(ge=1, le=4096)
    jpeg_b64: str = Field(min_length=4, max_length=(PREVIEW_MAX_JPEG_BYTES + 2) // 3 * 4)


class PreviewAck(_Wire):
    """Server → robot: the preview ``seq`` has arrived; the next may be sent."""

    type: Literal["preview_ack"] = "preview_ack"
    seq: int


UpFrame = Annotated[Hello | Batch | Preview, Field(discriminator="type")]
DownFrame = Annotated[
    Welcome | Ack | Command | LinkError | PreviewLease | PreviewAck, Field(discriminator="type")
]


def up_adapter() -> TypeAdapter[Hello | Batch | Preview]:
    return TypeAdapter(UpFrame)


def down_adapter() -> TypeAdapter[Welcome | Ack | Command | LinkError | PreviewLease | PreviewAck]:
    return TypeAdapter(DownFrame)
