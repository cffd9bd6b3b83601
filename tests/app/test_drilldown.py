"""A metrics group's drill-down: GET /runs and GET /interventions with ``group_by`` and
``group`` list exactly the runs and interventions that the group counted."""

from __future__ import annotations

import pytest

from app.db import now_utc
from tests.fleet import Fleet


def _seed(fleet: Fleet) -> None:
    """Four runs on two fields over two weeks, one without a model, one by the LiDAR."""
    with fleet.db.write() as conn:
        conn.execute(
            "INSERT INTO fields (id, name, crop, row_spacing_m, created_utc) "
            "VALUES (1, 'north', 'corn', 0.76, ?), (2, 'south', 'soybean', 0.76, ?)",
            (now_utc(), now_utc()),
        )
        runs = [  # id, robot, field, stage, system, model, start, distance, causes
            ("a", fleet.robot_id, 1, "early", "cropfollow", "m1", "2026-07-06T10:00:00.000+00:00",
             400.0, []),
            ("b", fleet.robot_id, 1, "late", "cropfollow", "m1", "2026-07-07T11:00:00.000+00:00",
             300.0, ["stalk_contact", "stalk_contact", "operator"]),
            ("c", fleet.other_robot_id, 2, "late", "lidar", None, "2026-07-13T10:00:00.000+00:00",
             500.0, ["operator"]),
            ("d", fleet.other_robot_id, 1, "late", "cropfollow", "m2",
             "2026-07-14T09:00:00.000+00:00", 250.0, ["stalk_contact", "stalk_contact"]),
        ]  # fmt: skip
        for rid, robot, field, stage, system, model, start, dist, causes in runs:
            conn.execute(
                "INSERT INTO runs (id, robot_id, field_id, row, growth_stage, system, speed_mps, "
                "model_version, started_utc, distance_m, started_by) "
                "VALUES (?, ?, ?, '1', ?, ?, 0.5, ?, ?, ?, 'test')",
                (rid, robot, field, stage, system, model, start, dist),
            )
            for i, cause in enumerate(causes):
                conn.execute(
                    "INSERT INTO interventions (run_id, robot_id, distance_along_row_m, time_utc, "
                    "cause, initiated_by, model_version, note) "
                    "VALUES (?, ?, ?, ?, ?, 'robot', ?, ?)",
                    (rid, robot, 10.0 * (i + 1), start, cause, model, f"{rid}{i}"),
                )


def _get(fleet: Fleet, path: str, **params: object) -> dict:
    r = fleet.client.get(f"/api/v1/{path}", params=params, headers=fleet.auth("viewer"))
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.parametrize(
    "group_by", ["run", "robot", "field", "growth_stage", "model_version", "system", "day", "week"]
)
def test_each_groups_runs_and_interventions_add_up_to_the_group(
    fleet: Fleet, group_by: str
) -> None:
    _seed(fleet)
    groups = _get(fleet, "metrics/m-per-intervention", group_by=group_by)["groups"]
    assert sum(g["runs"] for g in groups) == 4
    for g in groups:
        key = g[group_by]
        runs = _get(fleet, "runs", group_by=group_by, group=key)
        assert runs["total"] == g["runs"], key
        assert sum(r["distance_m"] for r in runs["items"]) == pytest.approx(g["distance_m"])
        assert sum(r["interventions"] for r in runs["items"]) == g["interventions"]
        found = _get(fleet, "interventions", group_by=group_by, group=key)
        assert found["total"] == g["interventions"], key
        assert {i["run_id"] for i in found["items"]} <= {r["id"] for r in runs["items"]}


def test_groups_by_week_and_model_name_the_runs_expected(fleet: Fleet) -> None:
    _seed(fleet)
    weeks = {g["week"]: g["runs"] for g in _get(fleet, "metrics/m-per-intervention", group_by="week")[
        "groups"
    ]}  # fmt: skip
    assert weeks == {"2026-W27": 2, "2026-W28": 2}  # %W: weeks from the first Monday
    ids = [r["id"] for r in _get(fleet, "runs", group_by="week", group="2026-W28")["items"]]
    assert ids == ["d", "c"]  # newest first
    none = _get(fleet, "runs", group_by="model_version", group="(none)")["items"]
    assert [r["id"] for r in none] == ["c"]


def test_filters_combine_with_a_group(fleet: Fleet) -> None:
    _seed(fleet)
    (north,) = _get(fleet, "metrics/m-per-intervention", group_by="field", field_id=1)["groups"]
    assert (north["runs"], north["distance_m"], north["interventions"]) == (3, 950.0, 5)
    lidar = _get(fleet, "metrics/m-per-intervention", group_by="system", system="lidar")
    assert [(g["system"], g["interventions"]) for g in lidar["groups"]] == [("lidar", 1)]
    late_north = _get(fleet, "runs", field_id=1, group_by="growth_stage", group="late")
    assert sorted(r["id"] for r in late_north["items"]) == ["b", "d"]
    since = _get(fleet, "runs", since="2026-07-07T00:00:00Z", until="2026-07-14T00:00:00Z")
    assert [r["id"] for r in since["items"]] == ["c", "b"]


def test_interventions_filter_by_the_runs_field_cause_and_start(fleet: Fleet) -> None:
    _seed(fleet)
    north = _get(fleet, "interventions", field_id=1)
    assert north["total"] == 5
    contact = _get(fleet, "interventions", field_id=1, cause="stalk_contact")
    assert sorted(i["note"] for i in contact["items"]) == ["b0", "b1", "d0", "d1"]
    started = _get(fleet, "interventions", run_since="2026-07-13T00:00:00Z")
    assert sorted(i["run_id"] for i in started["items"]) == ["c", "d", "d"]
    lidar = _get(fleet, "interventions", system="lidar")
    assert [i["note"] for i in lidar["items"]] == ["c0"]


@pytest.mark.parametrize("path", ["runs", "interventions"])
def test_a_grouping_without_its_group_is_refused_with_how_to_fix(fleet: Fleet, path: str) -> None:
    r = fleet.client.get(
        f"/api/v1/{path}", params={"group_by": "week"}, headers=fleet.auth("viewer")
    )
    assert r.status_code == 422
    assert "group_by and group go together" in r.text
