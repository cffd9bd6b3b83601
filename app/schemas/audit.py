"""The audit log."""

from __future__ import annotations

from pydantic import BaseModel, Field


class AuditEntry(BaseModel):
    id: int
    time_utc: str
    actor: str = Field(description="user:<name>, robot:<name>, cli or rollout:<id>")
    action: str
    target: str
    detail: str = Field(description="the action's details as JSON text")
