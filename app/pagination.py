"""``limit`` / ``offset`` for every list endpoint, and the page they answer with."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from typing import Annotated, Any, Generic, TypeVar

from fastapi import Depends, Query
from pydantic import BaseModel, Field

MAX_LIMIT = 500
T = TypeVar("T", bound=BaseModel)


class PageParams(BaseModel):
    limit: int
    offset: int


async def page_params(
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT, description="items per page")] = 100,
    offset: Annotated[int, Query(ge=0, description="items to skip")] = 0,
) -> PageParams:
    return PageParams(limit=limit, offset=offset)


Paging = Annotated[PageParams, Depends(page_params)]


class Page(BaseModel, Generic[T]):
    """One page of a list and how many items match its filters over every page."""

    items: list[T]
    total: int = Field(description="items matching the filters, on every page")
    limit: int
    offset: int


def page(
    conn: sqlite3.Connection,
    table_sql: str,
    where: list[str],
    args: list[Any],
    order: str,
    paging: PageParams,
    item: type[T],
    columns: str = "*",
    convert: Callable[[sqlite3.Row], dict[str, Any]] = dict,
) -> Page[T]:
    """One page of ``SELECT columns FROM table_sql WHERE … ORDER BY order`` and the total;
    each row through ``convert`` (JSON columns parsed, say) into an ``item``."""
    clause = " AND ".join(where) if where else "1 = 1"
    total = conn.execute(f"SELECT COUNT(*) FROM {table_sql} WHERE {clause}", args).fetchone()[0]
    rows = conn.execute(
        f"SELECT {columns} FROM {table_sql} WHERE {clause} ORDER BY {order} LIMIT ? OFFSET ?",
        [*args, paging.limit, paging.offset],
    ).fetchall()
    return Page[item](  # type: ignore[valid-type]
        items=[item.model_validate(convert(r)) for r in rows],
        total=total,
        limit=paging.limit,
        offset=paging.offset,
    )


def filters(*conditions: tuple[str, Any]) -> tuple[list[str], list[Any]]:
    """``("robot_id = ?", value)`` pairs → WHERE terms and arguments, skipping None values."""
    where = [sql for sql, value in conditions if value is not None]
    args = [value for _, value in conditions if value is not None]
    return where, args
