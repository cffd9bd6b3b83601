"""User names are case-insensitive: one unique index on ``name COLLATE NOCASE``.

"Ann" and "ann" would be two accounts that people take for one (and log in to by either
spelling). A database that already holds such a pair cannot get the index; the migration
stops with the names and how to fix it, and stays pending until one is renamed. Names are
ASCII (``UserCreate``'s pattern), which NOCASE folds fully.
"""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE UNIQUE INDEX users_name_nocase ON users (name COLLATE NOCASE);
"""


class CaseClashError(RuntimeError):
    """Users whose names differ only in case; the message names them and the fix."""


def apply(db: Database) -> None:
    clashes = db.execute(
        "SELECT group_concat(id || ' ' || quote(name), ', ') FROM users "
        "GROUP BY name COLLATE NOCASE HAVING COUNT(*) > 1 ORDER BY MIN(id)"
    ).fetchall()
    if clashes:
        raise CaseClashError(
            "user names are now case-insensitive, but these users differ only in case: "
            + "; ".join(row[0] for row in clashes)
            + ". Rename all but one of each group (e.g. `UPDATE users SET name = 'ann2' "
            "WHERE id = …` with sqlite3 on the database, with the server stopped), then start "
            "the server or run `cropfollow server migrate` again"
        )
    run_statements(db, SQL)
