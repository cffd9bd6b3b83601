"""Metres per intervention by run, robot, field, growth stage, model version, system or time
window; the run filters here are the ones the runs and interventions lists take too."""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Query

from app.db import iso_param
from app.deps import Db, Viewer
from app.schemas.metrics import Group, MetricsGroup, MetricsReport
from app.services.metrics import RunSelection, per_metre
from cropfollow.messages import System
from cropfollow.stats import CONFIDENCE

router = APIRouter(tags=["metrics"])


async def run_filters(
    robot_id: int | None = None,
    field_id: int | None = None,
    model_version: str | None = None,
    growth_stage: Literal["early", "late"] | None = None,
    system: System | None = None,
    since: Annotated[datetime | None, Query(description="runs started at or after")] = None,
    until: Annotated[datetime | None, Query(description="runs started before")] = None,
) -> RunSelection:
    """The runs a request's filters select (the metrics' and the runs list's)."""
    return RunSelection(
        robot_id=robot_id,
        field_id=field_id,
        model_version=model_version,
        growth_stage=growth_stage,
        system=system,
        since=iso_param(since),
        until=iso_param(until),
    )


FilteredRuns = Annotated[RunSelection, Depends(run_filters)]


async def run_selection(
    filtered: FilteredRuns,
    group_by: Annotated[
        Group | None, Query(description="with group: only the runs of one metrics group")
    ] = None,
    group: Annotated[
        str | None,
        Query(
            max_length=200,
            description="a group's key as the metrics report it ('r1', '2026-W27', '(none)')",
        ),
    ] = None,
) -> RunSelection:
    """The runs a request selects (its filters, and one metrics group where named)."""
    try:
        return replace(filtered, group_by=group_by, group=group)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from exc


SelectedRuns = Annotated[RunSelection, Depends(run_selection)]


# exclude_unset: a group carries only the key that ``group_by`` names
@router.get("/metrics/m-per-intervention", response_model_exclude_unset=True)
def m_per_intervention(
    db: Db, who: Viewer, selection: FilteredRuns, group_by: Group = "all"
) -> MetricsReport:
    """Distance driven, interventions, metres per intervention and its 95% interval per group.

    The interval is the exact (Garwood) Poisson one on the count; with no interventions the
    point value and upper bound are null and the lower bound is distance / 3.689, the same
    interval's upper end at a count of zero. ``GET /runs`` with ``group_by`` and ``group``
    (and the same filters) lists the runs one group counted."""
    with db.read() as conn:
        rows = per_metre(conn, group_by, selection)
    return MetricsReport(
        group_by=group_by, confidence=CONFIDENCE, groups=[MetricsGroup(**r) for r in rows]
    )
