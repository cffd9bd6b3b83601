"""The app factory: settings → migrated database → routers under /api/v1."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from app.config import Settings, load_settings
from app.db import Database, migrate
from app.routes import (
    audit,
    fields,
    health,
    link,
    metrics,
    models,
    people,
    robots,
    rollouts,
    runs,
    stream,
)
from app.services.broker import Broker
from app.services.links import Links

API = "/api/v1"


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or load_settings()
    migrate(settings.db)  # pending migrations, each in its own transaction

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        app.state.db.close()

    app = FastAPI(
        title="CropFollow fleet server",
        version="1",
        description="Robots, runs, telemetry, interventions per metre, models and rollouts.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = Database(settings.db)
    app.state.broker = Broker()
    app.state.links = Links()

    @app.exception_handler(OverflowError)
    async def _too_large(request: Request, exc: OverflowError) -> JSONResponse:
        # sqlite3 refuses integers beyond 64 bits; such an id or offset matches nothing stored
        return JSONResponse({"detail": "a number in the request is too large (max 2^63 - 1)"}, 422)

    for module in (health, people, robots, fields, runs, metrics, models, rollouts, audit,
                   stream, link):  # fmt: skip
        app.include_router(module.router, prefix=API)
    return app
