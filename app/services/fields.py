"""A field's rows: from its GeoJSON where given (each LineString a row, its length measured),
else from the rows its runs named; with this season's runs, interventions and robots."""

from __future__ import annotations

import itertools
import math
import re
import sqlite3
from dataclasses import dataclass, field
from typing import Any

EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG), for lengths between lon/lat points
# A foreign member of the GeoJSON object saying its positions are local metres (x, y) rather
# than RFC 7946's longitude / latitude in degrees: a field surveyed without GNSS.
LOCAL_METRES_MEMBER = ("coordinate_units", "m")


class GeometryError(ValueError):
    """GeoJSON that is not rows: what is wrong and where."""


@dataclass
class RowLine:
    name: str
    length_m: float | None
    points: list[list[float]] = field(default_factory=list)


def _lines(obj: dict[str, Any], where: str) -> list[tuple[dict[str, Any], list[Any]]]:
    """(properties, positions) of every LineString in ``obj``, in order."""
    kind = obj.get("type")
    if kind == "FeatureCollection":
        features = obj.get("features")
        if not isinstance(features, list):
            raise GeometryError(f"{where}: a FeatureCollection needs a 'features' list")
        out = []
        for i, f in enumerate(features):
            if not isinstance(f, dict):
                raise GeometryError(f"{where}.features[{i}] is not an object")
            out += _lines(f, f"{where}.features[{i}]")
        return out
    if kind == "Feature":
        geometry = obj.get("geometry")
        if not isinstance(geometry, dict):
            raise GeometryError(f"{where}: a Feature needs a 'geometry' object")
        props = obj.get("properties") if isinstance(obj.get("properties"), dict) else {}
        return [({**props, **p}, c) for p, c in _lines(geometry, f"{where}.geometry")]
    coords = obj.get("coordinates")
    if kind == "LineString":
        return [({}, _positions(coords, f"{where}.coordinates"))]
    if kind == "MultiLineString":
        if not isinstance(coords, list):
            raise GeometryError(f"{where}.coordinates must be a list of LineStrings' positions")
        return [({}, _positions(c, f"{where}.coordinates[{i}]")) for i, c in enumerate(coords)]
    raise GeometryError(
        f"{where} is a {kind!r}; rows are LineStrings (or a MultiLineString, or Features and "
        "a FeatureCollection of them)"
    )


def _positions(coords: Any, where: str) -> list[list[float]]:
    ok = isinstance(coords, list) and len(coords) >= 2
    ok = ok and all(
        isinstance(p, list)
        and 2 <= len(p) <= 3
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in p)
        for p in coords
    )
    if not ok:
        raise GeometryError(f"{where} must be 2 or more positions, each [x, y] (or [x, y, z])")
    return [[float(v) for v in p[:2]] for p in coords]


def _haversine_m(a: list[float], b: list[float]) -> float:
    lon1, lat1, lon2, lat2 = map(math.radians, (a[0], a[1], b[0], b[1]))
    h = (
        math.sin((lat2 - lat1) / 2) ** 2
        + math.cos(lat1) * math.cos(lat2) * math.sin((lon2 - lon1) / 2) ** 2
    )
    return 2 * EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(h)))


def row_lines(geojson: dict[str, Any]) -> tuple[list[RowLine], list[str]]:
    """The rows a field's GeoJSON draws, in its order, and any warnings. A row's name is its
    ``row`` (or ``name``) property, else its position from 1. Lengths follow RFC 7946
    (lon/lat degrees) unless the object says ``"coordinate_units": "m"``."""
    lines = _lines(geojson, "rows_geojson")
    metres = geojson.get(LOCAL_METRES_MEMBER[0]) == LOCAL_METRES_MEMBER[1]
    warnings: list[str] = []
    in_degrees = all(abs(x) <= 180 and abs(y) <= 90 for _, pts in lines for x, y in pts)
    if not metres and not in_degrees:
        warnings.append(
            "rows_geojson has positions outside longitude/latitude range and does not say "
            '"coordinate_units": "m"; row lengths are unknown (add that member for local metres)'
        )
    out = []
    for i, (props, pts) in enumerate(lines):
        label = props.get("row", props.get("name"))
        name = str(label) if isinstance(label, str | int) and str(label) else str(i + 1)
        if metres:
            length: float | None = sum(math.dist(a, b) for a, b in itertools.pairwise(pts))
        elif in_degrees:
            length = sum(_haversine_m(a, b) for a, b in itertools.pairwise(pts))
        else:
            length = None
        out.append(RowLine(name, length, pts))
    return out, warnings


def _natural(name: str) -> tuple[Any, ...]:
    """'row 10' after 'row 9': digits compare as numbers."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _row(index: int, name: str, length_m: float | None, from_geojson: bool) -> dict[str, Any]:
    return {
        "index": index,
        "name": name,
        "length_m": length_m,
        "from_geojson": from_geojson,
        "runs": 0,
        "distance_m": 0.0,
        "done": False,
        "interventions": [],
    }


def field_rows(
    conn: sqlite3.Connection, field_row: sqlite3.Row, geojson: dict[str, Any] | None, since: str
) -> dict[str, Any]:
    """The field's rows with their season (runs started at or after ``since``): runs,
    distance, whether one completed, interventions; and the robots on a run in it now."""
    warnings: list[str] = []
    lines: list[RowLine] = []
    if geojson:
        try:
            lines, warnings = row_lines(geojson)
        except GeometryError as exc:
            warnings.append(f"{exc}; the rows are those its runs named")
    runs = conn.execute(
        "SELECT id, row, distance_m, end_reason, ended_utc FROM runs "
        "WHERE field_id = ? AND started_utc >= ?",
        (field_row["id"], since),
    ).fetchall()
    known = {line.name for line in lines}
    extra = sorted({r["row"] for r in runs} - known, key=_natural)
    rows: dict[str, dict[str, Any]] = {}
    for n, line in enumerate([*lines, *(RowLine(n, None) for n in extra)]):
        if line.name in rows:
            warnings.append(f"two rows are named {line.name!r}; the first is shown")
            continue
        rows[line.name] = _row(len(rows), line.name, line.length_m, n < len(lines))
    row_of_run = {}
    for r in runs:
        row = rows[r["row"]]
        row_of_run[r["id"]] = r["row"]
        row["runs"] += 1
        row["distance_m"] += r["distance_m"]
        row["done"] = row["done"] or r["end_reason"] == "completed"
    for i in conn.execute(
        "SELECT i.id, i.run_id, i.distance_along_row_m, i.cause, i.time_utc FROM interventions i "
        "JOIN runs r ON r.id = i.run_id WHERE r.field_id = ? AND r.started_utc >= ? "
        "ORDER BY i.time_utc",
        (field_row["id"], since),
    ).fetchall():
        rows[row_of_run[i["run_id"]]]["interventions"].append(dict(i))
    robots = conn.execute(
        "SELECT b.id AS robot_id, b.name, b.mode, r.id AS run_id, r.row, "
        "COALESCE(CASE WHEN b.run_id = r.id THEN b.distance_along_row_m END, r.distance_m) "
        "AS distance_along_row_m FROM runs r JOIN robots b ON b.id = r.robot_id "
        "WHERE r.field_id = ? AND r.ended_utc IS NULL ORDER BY b.name",
        (field_row["id"],),
    ).fetchall()
    for b in robots:  # a robot on a run started before `since` still drives a row
        if b["row"] not in rows:
            rows[b["row"]] = _row(len(rows), b["row"], None, False)
    return {
        "field_id": field_row["id"],
        "name": field_row["name"],
        "row_spacing_m": field_row["row_spacing_m"],
        "since_utc": since,
        "rows": list(rows.values()),
        "robots": [dict(b) for b in robots],
        "warnings": warnings,
    }
