"""The app factory: settings → migrated database → routers under /api/v1."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from anyio import CapacityLimiter
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse

from app import redaction
from app.admission import LoginAdmissionMiddleware
from app.config import Settings, load_settings
from app.db import Database, migrate
from app.frontend import mount_frontend
from app.headers import SecurityHeadersMiddleware, docs_csp, without_secret_inputs
from app.limits import BodyLimitMiddleware, finite
from app.routes import (
    audit,
    camera,
    clips,
    fields,
    health,
    labels,
    link,
    metrics,
    models,
    people,
    robots,
    rollouts,
    runs,
    stream,
)
from app.routes import help as help_requests
from app.services.broker import Broker
from app.services.clip_tickets import ClipTickets
from app.services.clips import UploadLocks
from app.services.links import Links
from app.services.logins import Logins, LoginThrottle, PasswordGate
from app.services.previews import Previews
from app.services.robots import RobotNotFoundError
from app.services.tickets import StreamTickets

API = "/api/v1"
# Threads for the robot links' database writes: one writes while one waits its turn on the
# writer lock (app.db.WriterLock); the rest wait as coroutines, holding no thread.
LINK_WRITER_THREADS = 2


def _local_docs(app: FastAPI) -> None:
    """/docs with Swagger UI's files served by this server, not fetched from a CDN."""
    from pathlib import Path

    import fastapi_offline
    from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
    from fastapi.staticfiles import StaticFiles

    # fastapi-offline ships Swagger UI 5 (which reads OpenAPI 3.1, as FastAPI writes it)
    static = Path(fastapi_offline.__file__).parent / "static"
    app.mount("/static/swagger", StaticFiles(directory=static), name="swagger")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        page = get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title}: API",
            swagger_js_url="/static/swagger/swagger-ui-bundle.js",
            swagger_css_url="/static/swagger/swagger-ui.css",
            swagger_favicon_url="/static/swagger/favicon.png",
            oauth2_redirect_url="/docs/oauth2-redirect",
        )
        page.headers["content-security-policy"] = docs_csp(bytes(page.body).decode())
        return page

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    async def oauth2_redirect() -> HTMLResponse:
        page = get_swagger_ui_oauth2_redirect_html()
        page.headers["content-security-policy"] = docs_csp(bytes(page.body).decode())
        return page


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or load_settings()
    migrate(settings.db)  # pending migrations, each in its own transaction

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        redaction.install()  # here: after uvicorn has set up its loggers
        yield
        app.state.logins.close()
        app.state.db.close()

    app = FastAPI(
        title="CropFollow fleet server",
        version="1",
        description="Robots, runs, telemetry, interventions per metre, models and rollouts.",
        lifespan=lifespan,
        docs_url=None,  # served below from the local Swagger UI bundle: a farm may be offline
        redoc_url=None,
    )
    _local_docs(app)
    app.add_middleware(BodyLimitMiddleware)  # 413 before a body over its route's limit is read
    # A login flood is refused before routing, each refusal held (a tarpit).
    app.add_middleware(LoginAdmissionMiddleware, hold_s=settings.login_refused_hold_s)
    app.add_middleware(SecurityHeadersMiddleware)  # outermost: on every answer, 413s too
    app.state.settings = settings
    app.state.db = Database(settings.db)
    app.state.broker = Broker()
    app.state.links = Links()
    # the robot links' writes (batches, acks of sends) take turns on a few threads of their
    # own: with one writer lock, more threads only wait, and a hundred links' batches waiting
    # in the shared pool left none for a request's dependencies (an e-stop waited ~0.4 s)
    app.state.link_writers = CapacityLimiter(LINK_WRITER_THREADS)
    app.state.tickets = StreamTickets()
    app.state.previews = Previews(app.state.links)  # camera previews, in memory
    app.state.clip_uploads = UploadLocks()  # one clip's chunks are written one at a time
    app.state.clip_tickets = ClipTickets()  # <img> tickets for clips' frames, in memory
    app.state.logins = Logins(
        PasswordGate(settings.password_hash_slots, settings.password_hash_wait_s),
        LoginThrottle(
            settings.login_max_failures,
            settings.login_lockout_s,
            settings.login_account_max_failures,
            settings.login_address_max_failures,
        ),
    )

    @app.exception_handler(OverflowError)
    async def _too_large(request: Request, exc: OverflowError) -> JSONResponse:
        # sqlite3 refuses integers beyond 64 bits; such an id or offset matches nothing stored
        return JSONResponse({"detail": "a number in the request is too large (max 2^63 - 1)"}, 422)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # as FastAPI's own 422, but a refused NaN or infinity is echoed as a string: JSON has
        # no such numbers, and rendering them would turn the 422 into a 500
        # and never an input that may hold a password, token or key
        errors = without_secret_inputs(list(exc.errors()))
        return JSONResponse({"detail": finite(jsonable_encoder(errors))}, 422)

    @app.exception_handler(RobotNotFoundError)
    async def _no_robot(request: Request, exc: RobotNotFoundError) -> JSONResponse:
        return JSONResponse({"detail": f"{exc} not found"}, 404)

    for module in (health, people, robots, fields, runs, metrics, models, rollouts, audit,
                   stream, link, camera, clips, labels):  # fmt: skip
        app.include_router(module.router, prefix=API)
    app.include_router(help_requests.router, prefix=API)
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            stream.document(generate())  # generate() keeps its schema in app.openapi_schema
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]
    mount_frontend(app)  # last: its route catches every path the API has not claimed
    return app
