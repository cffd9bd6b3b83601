"""Metres per intervention by run, robot, field, growth stage, model version or time window."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from fastapi import APIRouter

from app.db import iso_param
from app.deps import Db, Viewer
from app.schemas.metrics import Group, MetricsGroup, MetricsReport
from app.services.metrics import per_metre
from cropfollow.stats import CONFIDENCE

router = APIRouter(tags=["metrics"])


# exclude_unset: a group carries only the key that ``group_by`` names
@router.get("/metrics/m-per-intervention", response_model_exclude_unset=True)
def m_per_intervention(
    db: Db,
    who: Viewer,
    group_by: Group = "all",
    robot_id: int | None = None,
    field_id: int | None = None,
    model_version: str | None = None,
    growth_stage: Literal["early", "late"] | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
) -> MetricsReport:
    """Distance driven, interventions, metres per intervention and its 95% interval per group.

    The interval is the exact (Garwood) Poisson one on the count; with no interventions the
    point value and upper bound are null and the lower bound is distance / 3.689, the same
    interval's upper end at a count of zero."""
    with db.read() as conn:
        rows = per_metre(
            conn,
            group_by,
            robot_id=robot_id,
            field_id=field_id,
            model_version=model_version,
            growth_stage=growth_stage,
            since=iso_param(since),
            until=iso_param(until),
        )
    return MetricsReport(
        group_by=group_by, confidence=CONFIDENCE, groups=[MetricsGroup(**r) for r in rows]
    )
