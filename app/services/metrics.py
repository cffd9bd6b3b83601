"""Metres per intervention, grouped, always with distance, count and a 95% Poisson interval."""

from __future__ import annotations

import sqlite3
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


def per_metre(
    conn: sqlite3.Connection,
    group_by: Group,
    *,
    robot_id: int | None = None,
    field_id: int | None = None,
    model_version: str | None = None,
    growth_stage: str | None = None,
    since: str | None = None,
    until: str | None = None,
) -> list[dict[str, Any]]:
    """One row per group: distance driven, interventions and metres per intervention (95%)."""
    key = GROUPS[group_by]
    where, args = ["1 = 1"], []
    for column, value in (
        ("r.robot_id", robot_id), ("r.field_id", field_id), ("r.model_version", model_version),
        ("r.growth_stage", growth_stage),
    ):  # fmt: skip
        if value is not None:
            where.append(f"{column} = ?")
            args.append(value)
    if since is not None:
        where.append("r.started_utc >= ?")
        args.append(since)
    if until is not None:
        where.append("r.started_utc < ?")
        args.append(until)
    rows = conn.execute(
        f"SELECT {key} AS grp, COUNT(*) AS runs, SUM(r.distance_m) AS distance_m, "
        "SUM((SELECT COUNT(*) FROM interventions i WHERE i.run_id = r.id)) AS interventions "
        "FROM runs r JOIN fields f ON f.id = r.field_id JOIN robots b ON b.id = r.robot_id "
        f"WHERE {' AND '.join(where)} GROUP BY grp ORDER BY grp",
        args,
    ).fetchall()
    out = []
    for r in rows:
        stats = per_intervention(float(r["distance_m"] or 0.0), int(r["interventions"] or 0))
        out.append({group_by: r["grp"], "runs": r["runs"], **stats.as_dict()})
    return out
