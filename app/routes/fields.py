"""Fields: name, crop, row spacing and (optionally) the rows as GeoJSON; each row's season."""

from __future__ import annotations

import json
import sqlite3
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status

from app.db import iso_param, iso_utc, now_utc
from app.deps import Agronomist, Db, Viewer, audit, not_found
from app.pagination import Page, Paging, page
from app.schemas.fields import FieldCreate, FieldPublic, FieldRows
from app.services.fields import field_rows

router = APIRouter(tags=["fields"])


def _parsed(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    d["rows_geojson"] = json.loads(d["rows_geojson"]) if d["rows_geojson"] else None
    return d


@router.get("/fields")
def list_fields(db: Db, who: Viewer, paging: Paging, crop: str | None = None) -> Page[FieldPublic]:
    with db.read() as conn:
        where, args = (["crop = ?"], [crop]) if crop else ([], [])
        return page(conn, "fields", where, args, "name", paging, FieldPublic, convert=_parsed)


@router.post("/fields", status_code=201)
def add_field(body: FieldCreate, db: Db, who: Agronomist) -> FieldPublic:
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
        row = conn.execute("SELECT * FROM fields WHERE id = ?", (cur.lastrowid,)).fetchone()
    return FieldPublic(**_parsed(row))


@router.get("/fields/{field_id}")
def get_field(field_id: int, db: Db, who: Viewer) -> FieldPublic:
    with db.read() as conn:
        row = conn.execute("SELECT * FROM fields WHERE id = ?", (field_id,)).fetchone()
    if row is None:
        raise not_found(f"field {field_id}")
    return FieldPublic(**_parsed(row))


@router.get("/fields/{field_id}/rows")
def get_field_rows(
    field_id: int,
    db: Db,
    who: Viewer,
    since: Annotated[
        datetime | None,
        Query(description="the season's start; by default 1 January of this year (UTC)"),
    ] = None,
) -> FieldRows:
    """The field's rows (from its GeoJSON, else the rows its runs named) with the season's
    runs, whether each was done, its interventions along it, and the robots on it now."""
    start = iso_param(since) or iso_utc(datetime(datetime.now(UTC).year, 1, 1, tzinfo=UTC))
    with db.read() as conn:
        row = conn.execute("SELECT * FROM fields WHERE id = ?", (field_id,)).fetchone()
        if row is None:
            raise not_found(f"field {field_id}")
        geojson = json.loads(row["rows_geojson"]) if row["rows_geojson"] else None
        return FieldRows(**field_rows(conn, row, geojson, start))
