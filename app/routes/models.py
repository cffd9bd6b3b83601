"""Model registry: upload (verified), list, download with HTTP Range, aliases with history."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from app.deps import Admin, Anyone, Config, Db, Viewer, audit, not_found
from app.pagination import Page, Paging, page
from app.schemas.models import (
    Alias,
    AliasHistoryEntry,
    AliasMove,
    AliasMoved,
    AliasPublic,
    ModelPublic,
    ModelUploaded,
)
from app.services import registry
from cropfollow.messages import VERSION_PATTERN
from cropfollow.modelpack import PACKAGE_SUFFIX

router = APIRouter(tags=["models"])
# a version in a path: what an upload accepts (cropfollow.messages.VERSION_PATTERN), else 422
VersionParam = Annotated[str, PathParam(pattern=VERSION_PATTERN, max_length=64)]


@router.get("/models")
def list_models(db: Db, who: Viewer, paging: Paging) -> Page[ModelPublic]:
    with db.read() as conn:
        return page(
            conn,
            "models",
            [],
            [],
            "uploaded_utc DESC",
            paging,
            ModelPublic,
            convert=registry.public,
        )


@router.post(
    "/models",
    status_code=201,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
            },
        }
    },
)
async def upload_model(request: Request, db: Db, who: Admin, settings: Config) -> ModelUploaded:
    """Upload a package made by `cropfollow model pack` as the request body.

    Refused (422, saying why) when the signature is not from a trusted key, a checksum is
    wrong, the manifest is incomplete, or the network does not run on its declared input;
    409 when the version exists with other contents (versions are immutable)."""
    data = bytearray()
    async for chunk in request.stream():
        data += chunk
        if len(data) > settings.max_upload_bytes:
            raise HTTPException(413, f"a package may be at most {settings.max_upload_bytes} bytes")
    try:
        package = await run_in_threadpool(registry.verify, bytes(data), settings.trusted_keys)
    except registry.RegistryError as exc:
        raise HTTPException(exc.status, str(exc)) from exc

    def keep() -> tuple[dict[str, Any], bool]:
        with db.write() as conn:
            row, created = registry.store(
                conn, settings.models_dir, bytes(data), package, who.label
            )
            if created:
                audit(conn, who, "model.upload", f"model:{row['version']}", sha256=row["sha256"])
            return row, created

    try:
        row, created = await run_in_threadpool(keep)
    except registry.RegistryError as exc:
        raise HTTPException(exc.status, str(exc)) from exc
    return ModelUploaded(**row, created=created)


@router.get("/models/{version}")
def get_model(version: VersionParam, db: Db, who: Viewer) -> ModelPublic:
    with db.read() as conn:
        row = conn.execute("SELECT * FROM models WHERE version = ?", (version,)).fetchone()
    if row is None:
        raise not_found(f"model version {version}")
    return ModelPublic(**registry.public(row))


@router.get(
    "/models/{version}/download",
    response_class=FileResponse,
    responses={
        200: {
            "description": "The package file (206 with a Range header: the range asked for)",
            "content": {
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}
            },
        }
    },
)
def download_model(version: str, db: Db, who: Anyone, settings: Config) -> FileResponse:
    """The package file; supports HTTP Range, so a robot resumes an interrupted download.

    People (any role) download any version; a robot only a version it was sent a
    ``deploy_model`` for (403 otherwise)."""
    with db.read() as conn:
        row = conn.execute(
            "SELECT file, sha256 FROM models WHERE version = ?", (version,)
        ).fetchone()
        allowed = who.kind != "robot" or registry.robot_may_download(conn, who.id, version)
    if row is None:
        raise not_found(f"model version {version}")
    if not allowed:
        raise HTTPException(
            403,
            f"robot {who.name} was not told to deploy {version}; a robot downloads only the "
            "versions a deploy_model command sends it",
        )
    path = settings.models_dir / row["file"]
    if not path.is_file():
        raise HTTPException(
            500, f"the stored file of {version} is missing from {settings.models_dir}"
        )
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"cropfollow-{version}{PACKAGE_SUFFIX}",
        headers={"ETag": f'"{row["sha256"]}"'},
    )


@router.get("/aliases")
def list_aliases(db: Db, who: Viewer) -> list[AliasPublic]:
    with db.read() as conn:
        rows = conn.execute("SELECT * FROM aliases ORDER BY alias").fetchall()
    return [AliasPublic(**dict(r)) for r in rows]


@router.put("/aliases/{alias}")
def move_alias(alias: Alias, body: AliasMove, db: Db, who: Admin, request: Request) -> AliasMoved:
    with db.write() as conn:
        try:
            moved = registry.move_alias(conn, alias, body.version, who.label)
        except registry.RegistryError as exc:
            raise HTTPException(exc.status, str(exc)) from exc
        audit(
            conn,
            who,
            "alias.move",
            f"alias:{alias}",
            version=body.version,
            previous=moved.previous,
        )
    return moved


@router.get("/aliases/{alias}/history")
def alias_history(alias: Alias, db: Db, who: Viewer, paging: Paging) -> Page[AliasHistoryEntry]:
    with db.read() as conn:
        return page(
            conn, "alias_history", ["alias = ?"], [alias], "id DESC", paging, AliasHistoryEntry
        )
