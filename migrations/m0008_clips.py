"""Clips (docs/flywheel.md), their frames' labels, and robots' camera calibrations.

``clips``: one row per clip, keyed by the sha256 of its ``.cfclip`` file. A robot's ``POST
/robots/{id}/clips`` makes the row (``uploading``, its metadata from the POST's ``meta``);
the last byte of a verified upload makes it ``stored`` (its metadata then read again from
the file's ``clip.json``, which is authoritative). The file itself lies on disk by hash
(``app.services.clips``). ``tags`` keeps the clip's tags object as sent; ``field_id``,
``row``, ``growth_stage``, ``distance_m`` and ``model_version`` are its known keys, as
columns to filter on. ``frame_count``, ``frame_width``, ``frame_height`` and ``camera`` (the
clip's own camera, ``cropfollow.camera.Camera.to_dict()``) are set when it is stored.
``refused`` says why the last completed upload was refused (the partial was discarded).
``requested``: a person asked for the clip (the robot's upload answers say so).

``intervention_id`` ties a clip to the intervention it shows. The rule: a clip whose trigger
is ``intervention`` or ``help_request`` (a help request becomes an intervention when it is
answered or its run ends) belongs to the intervention of the same robot and run whose
``distance_along_row_m`` is nearest the clip's ``distance_m``, if within 1.0 m (the robot
stops, or nearly, where it triggers; a second intervention a metre on is another one); on
a tie the earlier intervention keeps it. Matched when the clip's row is made or stored
(``app.services.clips.match_intervention``) and, for an intervention that arrives later
(a help request answered after the clip went up), by the trigger below. A released
migration is never edited: a change to the rule is a new migration replacing the trigger.

``clip_labels``: every label ever saved for a frame (``frame_index`` is the frame's
``index`` in ``clip.json``): the annotation as JSON, the φ, d, roll and pitch computed from
it, the camera used (JSON) and the calibration row it came from (null: the default camera),
who and when. Saving a new label for a frame supersedes the current one (``superseded_utc``,
``superseded_by``) instead of deleting it, so a frame's history stays; at most one label per
frame is current (the partial unique index).

``robot_cameras``: each camera calibration set for a robot, with who and when; the newest
row per robot is its calibration (none: ``cropfollow.camera.Camera.default()``).
"""

from __future__ import annotations

from sqlite_utils import Database

from migrations._sql import run_statements

SQL = """
CREATE TABLE clips (
    sha256 TEXT PRIMARY KEY CHECK (length(sha256) = 64),
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    run_id TEXT,
    intervention_id INTEGER REFERENCES interventions(id),
    trigger TEXT NOT NULL CHECK (trigger IN ('intervention', 'help_request', 'estop',
        'capture', 'high_sigma', 'shadow_disagreement')),
    trigger_stamp_s REAL,
    intervention_cause TEXT,
    tags TEXT NOT NULL DEFAULT '{}',
    field_id INTEGER,
    row TEXT,
    growth_stage TEXT,
    distance_m REAL,
    model_version TEXT,
    camera TEXT,
    frame_count INTEGER,
    frame_width INTEGER,
    frame_height INTEGER,
    bytes INTEGER NOT NULL CHECK (bytes > 0),
    bytes_received INTEGER NOT NULL DEFAULT 0,
    state TEXT NOT NULL DEFAULT 'uploading' CHECK (state IN ('uploading', 'stored')),
    requested INTEGER NOT NULL DEFAULT 0,
    requested_by TEXT,
    requested_utc TEXT,
    reason TEXT CHECK (reason IS NULL OR reason IN ('weeds_occlusion', 'gap', 'canopy_closure',
        'lodging', 'end_of_row', 'obstacle', 'wrong_row', 'false_alarm')),
    reason_by TEXT,
    reason_utc TEXT,
    refused TEXT,
    created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL,
    stored_utc TEXT
);
CREATE INDEX clips_robot ON clips(robot_id, created_utc);
CREATE INDEX clips_run ON clips(run_id, distance_m);
CREATE INDEX clips_created ON clips(created_utc);
CREATE TABLE robot_cameras (
    id INTEGER PRIMARY KEY,
    robot_id INTEGER NOT NULL REFERENCES robots(id),
    camera TEXT NOT NULL,
    set_by TEXT NOT NULL,
    set_utc TEXT NOT NULL
);
CREATE INDEX robot_cameras_robot ON robot_cameras(robot_id, id);
CREATE TABLE clip_labels (
    id INTEGER PRIMARY KEY,
    sha256 TEXT NOT NULL REFERENCES clips(sha256),
    frame_index INTEGER NOT NULL CHECK (frame_index >= 0),
    annotation TEXT NOT NULL,
    heading_deg REAL NOT NULL,
    distance_ratio REAL NOT NULL,
    roll_deg REAL NOT NULL,
    pitch_deg REAL NOT NULL,
    camera TEXT NOT NULL,
    calibration_id INTEGER REFERENCES robot_cameras(id),
    labelled_by TEXT NOT NULL,
    labelled_utc TEXT NOT NULL,
    superseded_utc TEXT,
    superseded_by INTEGER REFERENCES clip_labels(id)
);
CREATE UNIQUE INDEX clip_labels_current ON clip_labels(sha256, frame_index)
    WHERE superseded_utc IS NULL;
CREATE INDEX clip_labels_frame ON clip_labels(sha256, frame_index, id);
CREATE INDEX clip_labels_time ON clip_labels(labelled_utc);
CREATE TRIGGER clips_match_intervention AFTER INSERT ON interventions BEGIN
    UPDATE clips SET intervention_id = NEW.id
    WHERE run_id = NEW.run_id
        AND robot_id = NEW.robot_id
        AND trigger IN ('intervention', 'help_request')
        AND distance_m IS NOT NULL
        AND abs(distance_m - NEW.distance_along_row_m) <= 1.0
        AND (
            intervention_id IS NULL
            OR abs(distance_m - NEW.distance_along_row_m) < (
                SELECT abs(clips.distance_m - i.distance_along_row_m)
                FROM interventions i WHERE i.id = clips.intervention_id
            )
        );
END;
"""


def apply(db: Database) -> None:
    run_statements(db, SQL)
