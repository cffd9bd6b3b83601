from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter

from app.db import iso_param
from app.deps import Admin, Db
from app.pagination import Page, Paging, filters, page
from app.schemas.audit import AuditEntry

router = APIRouter(tags=["audit"])


@router.get("/audit")
def list_audit(
    db: Db,
    who: Admin,
    paging: Paging,
    actor: str | None = None,
    action: str | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
) -> Page[AuditEntry]:
    """Who did what: commands, e-stops, model uploads, alias moves, rollouts, users, robots."""
    with db.read() as conn:
        where, args = filters(
            ("actor = ?", actor),
            ("action = ?", action),
            ("time_utc >= ?", iso_param(since)),
            ("time_utc < ?", iso_param(until)),
        )
        return page(conn, "audit", where, args, "id DESC", paging, AuditEntry)
