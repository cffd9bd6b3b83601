"""Runs (started from a tablet, ended by the robot) and interventions."""

from __future__ import annotations

from pydantic import BaseModel, Field

from app.schemas.base import RequestBody
from app.schemas.robots import CommandPublic
from cropfollow.messages import (
    MAX_DISTANCE_M,
    MAX_TEXT_CHARS,
    InterventionCause,
    RunSpec,
    System,
)


class RunCreate(RunSpec):
    """The run to start: the same fields as the ``start_run`` command's arguments (the server
    adds the run's id)."""


class RunPublic(BaseModel):
    id: str
    robot_id: int
    field_id: int
    row: str
    growth_stage: str
    system: System | str  # str: runs stored before systems were a closed set
    speed_mps: float
    model_version: str | None = Field(description="the model the robot ran when it started")
    started_utc: str
    ended_utc: str | None
    distance_m: float = Field(description="distance driven so far (final once ended)")
    end_reason: str | None
    started_by: str


class RunStarted(RunPublic):
    command: CommandPublic = Field(description="the start_run command queued for the robot")


class RunDetail(RunPublic):
    interventions: int = Field(description="how many interventions the run has had")


class InterventionCreate(RequestBody):
    distance_along_row_m: float = Field(ge=0, le=MAX_DISTANCE_M)
    cause: InterventionCause = "operator"
    note: str = Field(default="", max_length=MAX_TEXT_CHARS)


class InterventionPublic(BaseModel):
    id: int
    run_id: str
    robot_id: int
    distance_along_row_m: float
    time_utc: str
    cause: InterventionCause | str  # str: causes stored before causes were a closed set
    initiated_by: str = Field(description="'robot', or the person who logged it")
    model_version: str | None
    note: str
