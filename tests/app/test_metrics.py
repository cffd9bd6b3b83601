"""Metres per intervention from stored runs, grouped, with counts and 95% intervals."""

from __future__ import annotations

import pytest

from app.db import now_utc
from cropfollow.stats import per_intervention
from tests.fleet import Fleet


def _seed(fleet: Fleet) -> None:
    with fleet.db.write() as conn:
        conn.execute(
            "INSERT INTO fields (id, name, crop, row_spacing_m, created_utc) "
            "VALUES (1, 'north', 'corn', 0.76, ?), (2, 'south', 'soybean', 0.76, ?)",
            (now_utc(), now_utc()),
        )
        runs = [  # id, robot, field, stage, model, start, distance, interventions
            ("a", fleet.robot_id, 1, "early", "m1", "2026-07-01T10:00:00.000+00:00", 400.0, 0),
            ("b", fleet.robot_id, 1, "late", "m1", "2026-07-01T11:00:00.000+00:00", 300.0, 3),
            ("c", fleet.other_robot_id, 2, "late", "m2", "2026-07-02T10:00:00.000+00:00", 500.0, 1),
        ]
        for rid, robot, field, stage, model, start, dist, n in runs:
            conn.execute(
                "INSERT INTO runs (id, robot_id, field_id, row, growth_stage, system, speed_mps, "
                "model_version, started_utc, distance_m, started_by) "
                "VALUES (?, ?, ?, '1', ?, 'cropfollow', 0.5, ?, ?, ?, 'test')",
                (rid, robot, field, stage, model, start, dist),
            )
            for i in range(n):
                conn.execute(
                    "INSERT INTO interventions (run_id, robot_id, distance_along_row_m, time_utc, "
                    "cause, initiated_by, model_version) VALUES (?, ?, ?, ?, 'stalk_contact', "
                    "'robot', ?)",
                    (rid, robot, 10.0 * i, start, model),
                )


def _get(fleet: Fleet, **params: str) -> list[dict]:
    r = fleet.client.get(
        "/api/v1/metrics/m-per-intervention", params=params, headers=fleet.auth("viewer")
    )
    assert r.status_code == 200, r.text
    return r.json()["groups"]


def test_grouped_metrics_carry_distance_count_and_interval(fleet: Fleet) -> None:
    _seed(fleet)
    (everything,) = _get(fleet)
    assert (everything["distance_m"], everything["interventions"]) == (1200.0, 4)
    expected = per_intervention(1200.0, 4)
    assert everything["m_per_intervention"] == 300.0
    assert everything["ci95_low_m"] == pytest.approx(expected.low_m)
    by_model = {g["model_version"]: g for g in _get(fleet, group_by="model_version")}
    assert (by_model["m1"]["distance_m"], by_model["m1"]["interventions"]) == (700.0, 3)
    by_stage = {g["growth_stage"]: g for g in _get(fleet, group_by="growth_stage")}
    early = by_stage["early"]
    assert early["m_per_intervention"] is None and early["ci95_low_m"] == pytest.approx(
        400 / 3.6889, rel=1e-4
    )
    assert early["interval"] == "Garwood exact Poisson"
    by_day = {g["day"]: g["runs"] for g in _get(fleet, group_by="day")}
    assert by_day == {"2026-07-01": 2, "2026-07-02": 1}
    (r2,) = _get(fleet, group_by="robot", robot_id=str(fleet.other_robot_id))
    assert (r2["robot"], r2["interventions"]) == ("r2", 1)
    assert _get(fleet, group_by="field", since="2026-07-02T00:00:00Z")[0]["field"] == "south"
    r = fleet.client.get(
        "/api/v1/metrics/m-per-intervention",
        params={"group_by": "colour"},
        headers=fleet.auth("viewer"),
    )
    assert r.status_code == 422
