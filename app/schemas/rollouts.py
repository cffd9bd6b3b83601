"""Staged rollouts of a model version and each robot's part in one."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field

from app.schemas.base import MAX_STAGE_ROBOTS, MAX_STAGES, RequestBody
from app.schemas.robots import Liveness
from cropfollow.messages import MAX_INT64, Version

RolloutState = Literal[
    "running", "paused", "halted", "completed", "aborted", "rolling_back", "rolled_back"
]
RobotRolloutState = Literal[
    "pending", "deploying", "installed", "failed", "rolling_back", "rolled_back",
    "rollback_impossible",
]  # fmt: skip


class RolloutCreate(RequestBody):
    version: Version
    stages: list[
        Annotated[list[Annotated[int, Field(le=MAX_INT64)]], Field(max_length=MAX_STAGE_ROBOTS)]
    ] = Field(
        min_length=1,
        max_length=MAX_STAGES,
        description="robot ids per stage: the canary robots first, then groups",
    )
    max_failures: int = Field(
        default=0, ge=0, le=MAX_INT64, description="failures tolerated before halting"
    )


class RolloutSummary(BaseModel):
    id: int
    version: str
    state: RolloutState
    stage: int = Field(description="the stage now deploying, from 0")
    stages: int
    max_failures: int
    detail: str
    created_by: str
    created_utc: str
    updated_utc: str


class RolloutRobot(BaseModel):
    robot_id: int
    name: str
    stage: int
    state: RobotRolloutState
    previous_version: str | None = Field(description="what a rollback returns the robot to")
    command_id: str | None
    detail: str
    updated_utc: str


class Rollout(RolloutSummary):
    robots: list[RolloutRobot]


class RolloutRobotLive(RolloutRobot):
    link: Liveness
    waiting: bool = Field(description="deploying (or rolling back) but not online: it waits")


class RolloutLive(RolloutSummary):
    robots: list[RolloutRobotLive]
