"""Metres per intervention, grouped, always with distance, count and a 95% Poisson interval;
and the run selection (filters and one group) that the metrics, the runs list and the
interventions list share, so a dashboard's drill-down lists exactly the runs a group counted."""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass
from typing import Any

from app.schemas.metrics import Group
from cropfollow.stats import per_intervention

# group name → SQL expression over runs r (joined to fields f and robots b)
GROUPS: dict[Group, str] = {
    "run": "r.id",
    "robot": "b.name",
    "field": "f.name",
    "growth_stage": "r.growth_stage",
    "model_version": "COALESCE(r.model_version, '(none)')",
    "system": "r.system",
    "day": "substr(r.started_utc, 1, 10)",
    "week": "strftime('%Y-W%W', substr(r.started_utc, 1, 19))",
    "all": "'all'",
}
# the runs with their field and robot, which every group expression above reads
RUN_JOINS = "JOIN fields f ON f.id = r.field_id JOIN robots b ON b.id = r.robot_id"
RUNS_JOINED = f"runs r {RUN_JOINS}"


@dataclass(frozen=True)
class RunSelection:
    """Which runs count: each filter that is not None, and (optionally) one group's runs
    (``group_by`` with ``group``, the group's key as the metrics report it)."""

    robot_id: int | None = None
    field_id: int | None = None
    model_version: str | None = None
    growth_stage: str | None = None
    system: str | None = None
    since: str | None = None  # runs started at or after (stored ISO form)
    until: str | None = None  # runs started before
    group_by: Group | None = None
    group: str | None = None

    def __post_init__(self) -> None:
        if (self.group_by is None) != (self.group is None):
            raise ValueError(
                "group_by and group go together: name a grouping and one of its groups' keys "
                "(as GET /metrics/m-per-intervention reports it), or neither"
            )

    def where(self) -> tuple[list[str], list[Any]]:
        """WHERE terms and their arguments over ``RUNS_JOINED``."""
        where: list[str] = []
        args: list[Any] = []
        for sql, value in (
            ("r.robot_id = ?", self.robot_id),
            ("r.field_id = ?", self.field_id),
            ("r.model_version = ?", self.model_version),
            ("r.growth_stage = ?", self.growth_stage),
            ("r.system = ?", self.system),
            ("r.started_utc >= ?", self.since),
            ("r.started_utc < ?", self.until),
        ):
            if value is not None:
                where.append(sql)
                args.append(value)
        if self.group_by is not None and self.group is not None:
            where.append(f"{GROUPS[self.group_by]} = ?")
            args.append(self.group)
        return where, args


def per_metre(
    conn: sqlite3.Connection, group_by: Group, selection: RunSelection | None = None
) -> list[dict[str, Any]]:
    """One row per group: distance driven, interventions and metres per intervention (95%)."""
    key = GROUPS[group_by]
    where, args = (selection or RunSelection()).where()
    rows = conn.execute(
        f"SELECT {key} AS grp, COUNT(*) AS runs, SUM(r.distance_m) AS distance_m, "
        "SUM((SELECT COUNT(*) FROM interventions i WHERE i.run_id = r.id)) AS interventions "
        f"FROM {RUNS_JOINED} WHERE {' AND '.join(where) or '1 = 1'} GROUP BY grp ORDER BY grp",
        args,
    ).fetchall()
    out = []
    for r in rows:
        stats = per_intervention(float(r["distance_m"] or 0.0), int(r["interventions"] or 0))
        out.append({group_by: r["grp"], "runs": r["runs"], **stats.as_dict()})
    return out
