"""Run a migration's SQL statement by statement, inside the migration's transaction.

(``executescript`` would commit first and so break the transaction.)"""

from __future__ import annotations

from sqlite_utils import Database


def run_statements(db: Database, sql: str) -> None:
    for statement in sql.split(";"):
        if statement.strip():
            db.execute(statement)
