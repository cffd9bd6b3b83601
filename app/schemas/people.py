"""Log-in tokens and user accounts."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from app.security import MIN_PASSWORD_CHARS, Role


class Token(BaseModel):
    access_token: str
    token_type: str = "bearer"
    expires_utc: str
    role: Role


class Me(BaseModel):
    """The person the bearer token stands for."""

    id: int
    name: str
    role: Role


class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.@-]+$")
    role: Role
    password: str = Field(min_length=MIN_PASSWORD_CHARS, max_length=1000)


class UserUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: Role | None = None
    disabled: bool | None = None
    password: str | None = Field(default=None, min_length=MIN_PASSWORD_CHARS, max_length=1000)


class UserPublic(BaseModel):
    id: int
    name: str
    role: Role
    disabled: bool
    created_utc: str
