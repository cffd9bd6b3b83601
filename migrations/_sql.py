"""Run a migration's SQL script statement by statement, inside the migration's transaction.

``sqlite3.Connection.executescript`` would COMMIT the open transaction first, so a failing
migration could leave half its changes behind; and splitting on ";" breaks a statement that
holds one (a string literal, a trigger body). SQLite's own tokenizer decides instead:
``sqlite3.complete_statement`` is true only at a ";" that ends a whole statement.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator

from sqlite_utils import Database


def statements(sql: str) -> Iterator[str]:
    """Each complete statement of ``sql`` with its ";"; ValueError for an unfinished one."""
    start = 0
    for end, char in enumerate(sql):
        if char == ";" and sqlite3.complete_statement(sql[start : end + 1]):
            yield sql[start : end + 1].strip()
            start = end + 1
    rest = sql[start:].strip()
    if rest and not sqlite3.complete_statement(rest + "\n;"):  # "\n": ends a -- comment
        raise ValueError(f"the SQL ends inside a statement (a quote or BEGIN left open): {rest!r}")
    if rest:
        yield rest  # a last statement without its ";", or comments (SQLite runs them as nothing)


def run_statements(db: Database, sql: str) -> None:
    for statement in list(statements(sql)):  # the whole script parses before any of it runs
        db.execute(statement)
