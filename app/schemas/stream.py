"""The server-sent events of ``/stream``: one model per topic, the contract of the tablet's
live state. Each event is ``event: <topic>`` and ``data: <JSON of the topic's model>``."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, create_model

from app.schemas.camera import CameraFrame
from app.schemas.help import HelpRequestPublic
from app.schemas.robots import CommandPublic, TelemetrySample
from app.schemas.rollouts import Rollout
from app.schemas.runs import InterventionPublic, RunPublic
from cropfollow.messages import StatusBody

RobotStatusEvent = create_model(
    "RobotStatusEvent",
    __doc__="A robot's new last status (topic fleet): the wire fields and when it was measured.",
    robot_id=(int, ...),
    time_utc=(str, ...),
    **{n: (f.annotation, f) for n, f in StatusBody.model_fields.items() if n != "kind"},
)


class RobotLinkEvent(BaseModel):
    """A robot's link came up or went down (topic fleet)."""

    robot_id: int
    link: Literal["online", "disconnected"]


class Lagged(BaseModel):
    """This subscriber fell behind and lost the oldest updates; refetch what it shows."""

    dropped: int


class StreamClosed(BaseModel):
    """The server ends this stream (the last event): its credential no longer holds — the
    token expired or was revoked (sign-out, a password change) or the user was disabled.
    Sign in again (or ask for a new ticket) to open another."""

    reason: str


class StreamTicketCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    topics: str = Field(
        default="fleet",
        max_length=2000,
        description="the topics the stream will name, comma-separated, as /stream takes them",
    )


class StreamTicket(BaseModel):
    """A single-use credential for ``/stream?ticket=…`` (an EventSource cannot send a
    header): valid ``expires_in_s`` seconds, once, for these topics or fewer."""

    ticket: str
    expires_in_s: float
    topics: list[str]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FleetMessage(_Message):
    event: Literal["fleet"]
    data: RobotStatusEvent | RobotLinkEvent  # type: ignore[valid-type]


class TelemetryMessage(_Message):
    event: str = Field(pattern=r"^telemetry:\d+$", description="telemetry:<robot id>")
    data: TelemetrySample  # type: ignore[valid-type]


class InterventionsMessage(_Message):
    event: Literal["interventions"]
    data: InterventionPublic


class CommandsMessage(_Message):
    event: Literal["commands"]
    data: CommandPublic


class RolloutsMessage(_Message):
    event: Literal["rollouts"]
    data: Rollout


class RunsMessage(_Message):
    event: Literal["runs"]
    data: RunPublic


class HelpMessage(_Message):
    """A help request asked, answered, or ended unanswered with its run."""

    event: Literal["help"]
    data: HelpRequestPublic


class CameraMessage(_Message):
    """A robot's new camera preview (while a tablet watches it: POST .../camera/watch)."""

    event: Literal["camera"]
    data: CameraFrame


class LaggedMessage(_Message):
    event: Literal["lagged"]
    data: Lagged


class ClosedMessage(_Message):
    event: Literal["closed"]
    data: StreamClosed


def _topic(message: Any) -> str:
    event = message["event"] if isinstance(message, dict) else message.event
    return str(event).partition(":")[0]


StreamMessage = Annotated[
    Annotated[FleetMessage, Tag("fleet")]
    | Annotated[TelemetryMessage, Tag("telemetry")]
    | Annotated[InterventionsMessage, Tag("interventions")]
    | Annotated[CommandsMessage, Tag("commands")]
    | Annotated[RolloutsMessage, Tag("rollouts")]
    | Annotated[RunsMessage, Tag("runs")]
    | Annotated[HelpMessage, Tag("help")]
    | Annotated[CameraMessage, Tag("camera")]
    | Annotated[LaggedMessage, Tag("lagged")]
    | Annotated[ClosedMessage, Tag("closed")],
    Discriminator(_topic),
]
# The model of each topic's data, for publishers (a topic's base: telemetry:<id> → telemetry).
TOPIC_MESSAGES: dict[str, type[_Message]] = {
    "fleet": FleetMessage,
    "telemetry": TelemetryMessage,
    "interventions": InterventionsMessage,
    "commands": CommandsMessage,
    "rollouts": RolloutsMessage,
    "runs": RunsMessage,
    "camera": CameraMessage,
    "help": HelpMessage,
}
