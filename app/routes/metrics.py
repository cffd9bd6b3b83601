"""Metres per intervention by run, robot, field, growth stage, model version or time window."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from fastapi import APIRouter

from app.db import iso_param
from app.deps import Db, Viewer
from app.services.metrics import per_metre
from cropfollow.stats import CONFIDENCE

router = APIRouter(tags=["metrics"])
Group = Literal[
    "run", "robot", "field", "growth_stage", "model_version", "system", "day", "week", "all"
]


@router.get("/metrics/m-per-intervention")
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
) -> dict[str, Any]:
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
    return {"group_by": group_by, "confidence": CONFIDENCE, "groups": rows}
