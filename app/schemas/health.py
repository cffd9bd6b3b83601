"""Liveness and schema state."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class Health(BaseModel):
    status: Literal["ok"]
    protocol: int = Field(description="the robot-link protocol this server speaks")
    pending_migrations: list[str] = Field(description="empty once the schema is up to date")
