"""Help requests: a robot that stopped and asked a person for help, and the person's answer.

A robot sends a ``HelpRequestBody`` (its own ``help_id``, unique per robot) and stands still;
a person answers it from the tablet (``POST /help-requests/{id}/answer``): ``resume``,
``skip_row`` or ``stop_run``. The answer is stored here with the intervention it was
recorded as and the ``answer_help`` command that took it to the robot. A request that no one
answered before its run ended (a stop, an e-stop) is ``ended``, and is recorded as an
intervention too, so that metres per intervention loses none.

``asked_utc`` is the robot's time of the request (its envelope's); ``answered_utc`` and
``ended_utc`` are the server's.
"""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE help_requests (
    id INTEGER PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    run_id TEXT NOT NULL REFERENCES runs(id),
    help_id TEXT NOT NULL,
    distance_along_row_m REAL NOT NULL,
    cause TEXT NOT NULL,
    reason TEXT NOT NULL,
    accepts TEXT NOT NULL,
    asked_utc TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'open' CHECK (state IN ('open', 'answered', 'ended')),
    answer TEXT CHECK (answer IS NULL OR answer IN ('resume', 'skip_row', 'stop_run')),
    note TEXT NOT NULL DEFAULT '',
    answered_by TEXT,
    answered_utc TEXT,
    ended_utc TEXT,
    intervention_id INTEGER REFERENCES interventions(id),
    command_id TEXT REFERENCES commands(id),
    UNIQUE (robot_id, help_id)
);
CREATE INDEX help_requests_state ON help_requests(state, asked_utc);
CREATE INDEX help_requests_run ON help_requests(run_id, state);
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
