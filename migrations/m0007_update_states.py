"""The robot's model updater's states (``cropfollow.messages.UpdateStateBody``) and the
generation of each deploy.

``update_states``: each robot's latest report, one row per robot, a column for every field of
the wire body (tests/app/test_migrations.py checks none is missing); replaced by a report
newer by seq in the same outbox, or from another outbox, as the robot's last status is.
``time_utc`` is the robot's time of the report, ``received_utc`` the server's.

``update_history``: each state a robot's updater reached (a download's progress within
``downloading`` updates the latest only), for a robot's updater screen and the fleet demo.

``robots.deploy_generation``: the last generation the server gave a ``deploy_model`` for the
robot; the next deploy gets one more, so only the newest may activate.

``rollout_robots``: the generation of the deploy the rollout sent the robot last, and the
robot's latest updater state for that deploy (``update_*``), which the rollout reads.
"""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE update_states (
    robot_id INTEGER PRIMARY KEY REFERENCES robots(id),
    version TEXT NOT NULL,
    state TEXT NOT NULL,
    rollout_id INTEGER,
    generation INTEGER,
    command_id TEXT,
    detail TEXT NOT NULL DEFAULT '',
    bytes_done INTEGER,
    bytes_total INTEGER,
    previous_version TEXT,
    rollback INTEGER NOT NULL DEFAULT 0,
    seq INTEGER NOT NULL,
    outbox INTEGER NOT NULL REFERENCES outboxes(id),
    time_utc TEXT NOT NULL,
    received_utc TEXT NOT NULL
);
CREATE TABLE update_history (
    id INTEGER PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    version TEXT NOT NULL,
    state TEXT NOT NULL,
    rollout_id INTEGER,
    generation INTEGER,
    detail TEXT NOT NULL DEFAULT '',
    bytes_done INTEGER,
    bytes_total INTEGER,
    time_utc TEXT NOT NULL,
    received_utc TEXT NOT NULL
);
CREATE INDEX update_history_robot ON update_history(robot_id, id);
ALTER TABLE robots ADD COLUMN deploy_generation INTEGER NOT NULL DEFAULT 0;
ALTER TABLE rollout_robots ADD COLUMN generation INTEGER;
ALTER TABLE rollout_robots ADD COLUMN update_state TEXT;
ALTER TABLE rollout_robots ADD COLUMN update_version TEXT;
ALTER TABLE rollout_robots ADD COLUMN update_detail TEXT NOT NULL DEFAULT '';
ALTER TABLE rollout_robots ADD COLUMN update_bytes_done INTEGER;
ALTER TABLE rollout_robots ADD COLUMN update_bytes_total INTEGER;
ALTER TABLE rollout_robots ADD COLUMN update_utc TEXT;
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
