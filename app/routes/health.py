from __future__ import annotations

from fastapi import APIRouter

from app.db import pending_migrations
from app.deps import Db
from app.schemas.health import Health
from cropfollow.messages import PROTOCOL

router = APIRouter(tags=["health"])


@router.get("/health")
def health(db: Db) -> Health:
    """Liveness and schema state; needs no authentication (load balancers call it)."""
    return Health(status="ok", protocol=PROTOCOL, pending_migrations=pending_migrations(db.path))
