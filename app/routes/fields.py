"""Fields: name, crop, row spacing and (optionally) the rows as GeoJSON."""

from __future__ import annotations

import json
import sqlite3
from typing import Any

from fastapi import APIRouter, HTTPException, status

from app.db import now_utc
from app.deps import Agronomist, Db, Viewer, audit, not_found
from app.pagination import Page, Paging, page
from app.schemas.fields import FieldCreate, FieldPublic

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
