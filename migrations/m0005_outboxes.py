"""Outbox epochs: a robot's sequence numbers are counted per outbox, not per robot.

A robot's outbox (``robot_agent.link.Outbox``) numbers its messages from 1. A new outbox (a
reflashed robot, a new SD card) starts at 1 again, and while ``received`` was keyed by
(robot, seq) every one of its messages was acknowledged as a duplicate and dropped. Now each
outbox names itself in the link's hello (``Hello.outbox_id``, a random id made with its
file) and the server keeps one sequence per (robot, outbox id): a new outbox is a new
sequence. A robot that names no outbox (an agent older than this migration) uses the legacy
outbox, id '' — the one every robot's existing sequence becomes here.

``robots.status_outbox`` is the outbox the robot's last status came from: a status replaces
it if it is newer by seq in the same outbox, or comes from another outbox (the robot now
speaks through a new one).
"""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE outboxes (
    id INTEGER PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    outbox_id TEXT NOT NULL,
    stored_seq INTEGER NOT NULL DEFAULT 0,
    first_seen_utc TEXT NOT NULL,
    last_seen_utc TEXT NOT NULL,
    UNIQUE (robot_id, outbox_id)
);
INSERT INTO outboxes (robot_id, outbox_id, stored_seq, first_seen_utc, last_seen_utc)
    SELECT id, '', stored_seq, created_utc, COALESCE(last_seen_utc, created_utc) FROM robots;
CREATE TABLE received_by_outbox (
    outbox INTEGER NOT NULL REFERENCES outboxes(id),
    seq INTEGER NOT NULL,
    PRIMARY KEY (outbox, seq)
) WITHOUT ROWID;
INSERT INTO received_by_outbox (outbox, seq)
    SELECT o.id, r.seq FROM received r
    JOIN outboxes o ON o.robot_id = r.robot_id AND o.outbox_id = '';
DROP TABLE received;
ALTER TABLE received_by_outbox RENAME TO received;
ALTER TABLE robots ADD COLUMN status_outbox INTEGER REFERENCES outboxes(id);
UPDATE robots SET status_outbox =
    (SELECT o.id FROM outboxes o WHERE o.robot_id = robots.id AND o.outbox_id = '');
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
