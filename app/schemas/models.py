"""The model registry: packages (immutable versions) and the aliases that point at them."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from app.schemas.base import RequestBody
from cropfollow.messages import Version

Alias = Literal["stable", "canary"]


class ModelPublic(BaseModel):
    version: str
    name: str
    sha256: str = Field(description="of the package file; also its download's ETag")
    bytes: int
    manifest: dict[str, Any] = Field(
        description="the package's manifest.json less its file list (see docs/models.md)"
    )
    metrics: dict[str, Any] = Field(description="the manifest's training metrics")
    uploaded_by: str
    uploaded_utc: str


class ModelUploaded(ModelPublic):
    created: bool = Field(description="false when these exact bytes were already stored")


class AliasMove(RequestBody):
    version: Version


class AliasPublic(BaseModel):
    alias: Alias
    version: str
    moved_utc: str


class AliasMoved(AliasPublic):
    previous: str | None = Field(description="the version the alias pointed at before")


class AliasHistoryEntry(BaseModel):
    id: int
    alias: Alias
    version: str
    previous: str | None
    moved_by: str
    moved_utc: str
