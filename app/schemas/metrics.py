"""Metres per intervention by group."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

Group = Literal[
    "run", "robot", "field", "growth_stage", "model_version", "system", "day", "week", "all"
]


class MetricsGroup(BaseModel):
    """One group's distance, count and metres per intervention with its interval. Exactly
    one of the group keys (run … all) is present: the one named by ``group_by``."""

    run: str | None = None
    robot: str | None = None
    field: str | None = None
    growth_stage: str | None = None
    model_version: str | None = None
    system: str | None = None
    day: str | None = None
    week: str | None = None
    all: str | None = None
    runs: int
    distance_m: float
    interventions: int
    m_per_intervention: float | None = Field(description="null with no interventions")
    ci95_low_m: float | None
    ci95_high_m: float | None = Field(description="null with no interventions")
    interval: str = Field(description="how the interval was computed")


class MetricsReport(BaseModel):
    group_by: Group
    confidence: float
    groups: list[MetricsGroup]
