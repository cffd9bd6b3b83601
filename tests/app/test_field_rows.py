"""A field's rows for the schematic: from GeoJSON (lengths measured), else from its runs;
the season's runs, done rows, interventions along each row, and the robots on it now."""

from __future__ import annotations

import math

import pytest

from app.services.fields import EARTH_RADIUS_M, row_lines
from tests.fleet import Fleet

ROW_SPACING_M = 0.76


def _line(row: object, coords: list[list[float]]) -> dict:
    return {"type": "Feature", "properties": {"row": row}, "geometry": {
        "type": "LineString", "coordinates": coords}}  # fmt: skip


def _add_field(fleet: Fleet, name: str, rows_geojson: dict | None) -> int:
    body = {"name": name, "crop": "corn", "row_spacing_m": ROW_SPACING_M}
    if rows_geojson is not None:
        body["rows_geojson"] = rows_geojson
    r = fleet.client.post("/api/v1/fields", json=body, headers=fleet.auth("agronomist"))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _run(fleet: Fleet, rid: str, robot: int, field: int, row: str, dist: float,
         end: str | None, started: str = "2026-07-01T10:00:00.000+00:00") -> None:  # fmt: skip
    with fleet.db.write() as conn:
        conn.execute(
            "INSERT INTO runs (id, robot_id, field_id, row, growth_stage, system, speed_mps, "
            "started_utc, ended_utc, distance_m, end_reason, started_by) "
            "VALUES (?, ?, ?, ?, 'late', 'cropfollow', 0.5, ?, ?, ?, ?, 'test')",
            (rid, robot, field, row, started, started if end else None, dist, end),
        )


def _rows(fleet: Fleet, field: int, **params: str) -> dict:
    r = fleet.client.get(
        f"/api/v1/fields/{field}/rows", params=params, headers=fleet.auth("viewer")
    )
    assert r.status_code == 200, r.text
    return r.json()


def test_lon_lat_rows_are_measured_on_the_earth() -> None:
    # 0.001° of latitude is 111.2 m anywhere; of longitude at 40° N, cos(40°) of that
    lines, warnings = row_lines({"type": "FeatureCollection", "features": [
        _line("A", [[-88.2, 40.0], [-88.2, 40.001]]),
        _line("B", [[-88.2, 40.0], [-88.199, 40.0]]),
    ]})  # fmt: skip
    degree_m = EARTH_RADIUS_M * math.pi / 180
    assert warnings == []
    assert [line.name for line in lines] == ["A", "B"]
    assert lines[0].length_m == pytest.approx(0.001 * degree_m, rel=1e-6)
    assert lines[1].length_m == pytest.approx(
        0.001 * degree_m * math.cos(math.radians(40)), rel=1e-4
    )


def test_local_metres_and_multilinestrings_and_unnamed_rows() -> None:
    lines, _ = row_lines({"type": "MultiLineString", "coordinate_units": "m",
                          "coordinates": [[[0, 0], [30, 40]], [[0, 0.76], [100, 0.76], [100, 10.76]]]})  # fmt: skip
    assert [(line.name, line.length_m) for line in lines] == [("1", 50.0), ("2", 110.0)]
    lines, warnings = row_lines({"type": "LineString", "coordinates": [[0, 0], [400, 0]]})
    assert lines[0].length_m is None and "coordinate_units" in warnings[0]


def test_a_field_whose_geojson_is_not_rows_is_refused_saying_where(fleet: Fleet) -> None:
    bad = {"type": "FeatureCollection", "features": [_line(1, [[0, 0]])]}
    r = fleet.client.post(
        "/api/v1/fields",
        json={"name": "x", "crop": "corn", "row_spacing_m": 0.76, "rows_geojson": bad},
        headers=fleet.auth("agronomist"),
    )
    assert r.status_code == 422
    assert "rows_geojson.features[0].geometry.coordinates must be 2 or more positions" in r.text


def test_rows_season_done_interventions_and_robots(fleet: Fleet) -> None:
    geo = {"type": "FeatureCollection", "coordinate_units": "m", "features": [
        _line(f"{i}", [[0, i * ROW_SPACING_M], [120, i * ROW_SPACING_M]]) for i in (1, 2, 3)
    ]}  # fmt: skip
    field = _add_field(fleet, "north", geo)
    _run(fleet, "done", fleet.robot_id, field, "1", 120.0, "completed")
    _run(fleet, "cut", fleet.robot_id, field, "2", 40.0, "stopped")
    _run(fleet, "old", fleet.robot_id, field, "3", 120.0, "completed",
         started="2025-06-01T10:00:00.000+00:00")  # fmt: skip
    _run(fleet, "now", fleet.other_robot_id, field, "3", 55.0, None)
    _run(fleet, "stray", fleet.robot_id, field, "10", 5.0, "stopped")  # not in the GeoJSON
    with fleet.db.write() as conn:
        conn.execute(
            "INSERT INTO interventions (run_id, robot_id, distance_along_row_m, time_utc, cause, "
            "initiated_by) VALUES ('cut', ?, 38.5, '2026-07-01T10:05:00.000+00:00', "
            "'stalk_contact', 'robot')",
            (fleet.robot_id,),
        )
        conn.execute(
            "UPDATE robots SET run_id = 'now', distance_along_row_m = 61.0, mode = 'running' "
            "WHERE id = ?",
            (fleet.other_robot_id,),
        )
    out = _rows(fleet, field, since="2026-01-01T00:00:00Z")
    rows = {r["name"]: r for r in out["rows"]}
    assert [r["name"] for r in out["rows"]] == ["1", "2", "3", "10"]
    assert [r["index"] for r in out["rows"]] == [0, 1, 2, 3]
    assert rows["1"]["length_m"] == 120.0 and rows["1"]["from_geojson"]
    assert (rows["1"]["done"], rows["2"]["done"], rows["3"]["done"]) == (True, False, False)
    assert rows["3"]["runs"] == 1  # last season's completed run does not count
    assert [i["distance_along_row_m"] for i in rows["2"]["interventions"]] == [38.5]
    assert rows["10"] == {**rows["10"], "from_geojson": False, "length_m": None, "runs": 1}
    (robot,) = out["robots"]
    assert (robot["name"], robot["row"], robot["distance_along_row_m"]) == ("r2", "3", 61.0)
    last_year = _rows(fleet, field, since="2025-01-01T00:00:00Z")
    assert {r["name"]: r["done"] for r in last_year["rows"]}["3"] is True


def test_rows_without_geojson_come_from_runs_in_natural_order(fleet: Fleet) -> None:
    field = _add_field(fleet, "plain", None)
    for i, row in enumerate(["row 10", "row 9", "row 1"]):
        _run(fleet, f"r{i}", fleet.robot_id, field, row, 10.0, "completed")
    out = _rows(fleet, field)  # this year's season by default
    assert [r["name"] for r in out["rows"]] == ["row 1", "row 9", "row 10"]
    assert out["since_utc"].startswith(f"{out['since_utc'][:4]}-01-01T00:00:00")
    assert (
        fleet.client.get("/api/v1/fields/999/rows", headers=fleet.auth("viewer")).status_code == 404
    )
