"""Staged rollouts of a model version and each robot's part in one."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field

from app.schemas.base import MAX_STAGE_ROBOTS, MAX_STAGES, RequestBody
from app.schemas.robots import Liveness
from cropfollow.messages import MAX_INT64, UpdateState, Version

RolloutState = Literal[
    "running", "paused", "halted", "completed", "aborted", "rolling_back", "rolled_back"
]
RobotRolloutState = Literal[
    "pending", "deploying", "installed", "failed", "rolling_back", "rolled_back",
    "rollback_impossible", "cancelled",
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


class UpdateReport(BaseModel):
    """A state the robot's model updater reported for a deploy
    (``cropfollow.messages.UpdateStateBody``)."""

    version: str = Field(description="the version being deployed")
    state: UpdateState
    generation: int | None = Field(description="the deploy's generation, as the robot echoed it")
    detail: str = Field(description="why, for failed / rolled_back / cancelled (verbatim)")
    bytes_done: int | None = Field(description="downloading: bytes so far")
    bytes_total: int | None = Field(description="downloading: the package's size")
    time_utc: str = Field(description="the robot's time of the report")


class RobotUpdateReport(UpdateReport):
    """A robot's updater report with what it was about."""

    rollout_id: int | None
    command_id: str | None
    previous_version: str | None = Field(description="the model active when the deploy began")
    rollback: bool = Field(description="the deploy was an explicit rollback")
    received_utc: str = Field(description="when the server stored it")


class RobotUpdater(BaseModel):
    """A robot's model updater as the server knows it (GET /robots/{id}/updater)."""

    robot_id: int
    deploy_generation: int = Field(
        description="the last generation given to a deploy_model for this robot (0: none)"
    )
    reports_updates: bool = Field(
        description="it has reported updater states: rollouts read them for this robot "
        "(else its status's model_version and model_healthy)"
    )
    latest: RobotUpdateReport | None = Field(description="its latest report; null if none")
    history: list[UpdateReport] = Field(description="the states it reached, newest first")


class RolloutRobot(BaseModel):
    robot_id: int
    name: str
    stage: int
    state: RobotRolloutState
    previous_version: str | None = Field(description="what a rollback returns the robot to")
    command_id: str | None
    detail: str
    updated_utc: str
    generation: int | None = Field(
        default=None, description="the generation of the deploy the rollout sent it last"
    )
    update: UpdateReport | None = Field(
        default=None,
        description="the robot's latest updater state for that deploy (null: none reported)",
    )


class Rollout(RolloutSummary):
    robots: list[RolloutRobot]


class RolloutRobotLive(RolloutRobot):
    link: Liveness
    waiting: bool = Field(description="deploying (or rolling back) but not online: it waits")


class RolloutLive(RolloutSummary):
    robots: list[RolloutRobotLive]
