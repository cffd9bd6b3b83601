"""Help requests: a robot that stopped and asks a person, and the person's answer."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from app.schemas.base import RequestBody
from cropfollow.messages import MAX_TEXT_CHARS, HelpAnswer, InterventionCause

# open: the robot stands and waits; answered: a person answered it (an intervention with the
# person's note); ended: its run ended (stopped, e-stopped) before anyone answered (an
# intervention too, noted "unanswered").
HelpState = Literal["open", "answered", "ended"]


class HelpAnswerCreate(RequestBody):
    answer: HelpAnswer = Field(
        description="resume: put back in the lane, go on; skip_row: the run ends here, "
        "completed as far as it got; stop_run: the run ends, stopped"
    )
    note: str = Field(
        default="",
        max_length=MAX_TEXT_CHARS,
        description="what the person did or saw, kept with the intervention",
    )


class HelpRequestPublic(BaseModel):
    id: int
    robot_id: int
    robot_name: str
    run_id: str
    help_id: str = Field(description="the robot's own id of this request")
    distance_along_row_m: float
    cause: InterventionCause | str  # str: a cause of a later protocol, shown as sent
    reason: str = Field(description="the robot's reason, for the person")
    accepts: list[HelpAnswer] = Field(description="the answers the robot accepts")
    asked_utc: str = Field(description="when the robot asked (its clock)")
    state: HelpState
    waited_s: float = Field(
        description="how long the robot has waited (open), or waited until it was answered "
        "or its run ended"
    )
    answer: HelpAnswer | None
    note: str = Field(description="the person's note with the answer (or why it ended)")
    answered_by: str | None
    answered_utc: str | None
    ended_utc: str | None = Field(description="when its run ended unanswered")
    intervention_id: int | None = Field(description="the intervention it was recorded as")
    command_id: str | None = Field(
        description="the answer_help command that takes the answer to the robot (follow it "
        "on GET /commands/{id} or the commands stream)"
    )
