"""Fields: name, crop, row spacing and (optionally) the rows as GeoJSON."""

from __future__ import annotations

import json
import sqlite3
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, status
from pydantic import BaseModel, ConfigDict, Field, field_validator

from app.db import now_utc
from app.deps import Agronomist, Db, Viewer, audit, not_found
from app.pagination import Paging, page

router = APIRouter(tags=["fields"])
GEOJSON_TYPES = ("FeatureCollection", "Feature", "LineString", "MultiLineString")


class FieldCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    crop: Literal["corn", "soybean", "sorghum", "other"]
    row_spacing_m: float = Field(gt=0.2, le=2.0, description="distance between row centres")
    rows_geojson: dict[str, Any] | None = Field(
        default=None, description="the rows as a GeoJSON FeatureCollection of LineStrings"
    )

    @field_validator("rows_geojson")
    @classmethod
    def _geojson(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        if v is not None and v.get("type") not in GEOJSON_TYPES:
            raise ValueError(f"rows_geojson must be GeoJSON of type {' or '.join(GEOJSON_TYPES)}")
        return v


def public(row: sqlite3.Row | dict[str, Any]) -> dict[str, Any]:
    d = dict(row)
    d["rows_geojson"] = json.loads(d["rows_geojson"]) if d["rows_geojson"] else None
    return d


@router.get("/fields")
def list_fields(db: Db, who: Viewer, paging: Paging, crop: str | None = None) -> dict[str, Any]:
    with db.read() as conn:
        where, args = (["crop = ?"], [crop]) if crop else ([], [])
        result = page(conn, "fields", where, args, "name", paging)
    result["items"] = [public(r) for r in result["items"]]
    return result


@router.post("/fields", status_code=201)
def add_field(body: FieldCreate, db: Db, who: Agronomist) -> dict[str, Any]:
    with db.write() as conn:
        if conn.execute("SELECT 1 FROM fields WHERE name = ?", (body.name,)).fetchone():
            raise HTTPException(status.HTTP_409_CONFLICT, f"a field named {body.name!r} exists")
        cur = conn.execute(
            "INSERT INTO fields (name, crop, row_spacing_m, rows_geojson, created_utc) "
            "VALUES (?, ?, ?, ?, ?)",
            (
                body.name,
                body.crop,
                body.row_spacing_m,
                json.dumps(body.rows_geojson) if body.rows_geojson else None,
                now_utc(),
            ),
        )
        audit(conn, who, "field.create", f"field:{body.name}")
        return public(
            conn.execute("SELECT * FROM fields WHERE id = ?", (cur.lastrowid,)).fetchone()
        )


@router.get("/fields/{field_id}")
def get_field(field_id: int, db: Db, who: Viewer) -> dict[str, Any]:
    with db.read() as conn:
        row = conn.execute("SELECT * FROM fields WHERE id = ?", (field_id,)).fetchone()
    if row is None:
        raise not_found(f"field {field_id}")
    return public(row)
