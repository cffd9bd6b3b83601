"""The server's schema as numbered sqlite-utils migrations, each in its own transaction.

A migration, once released, is never edited: a change to the schema is a new numbered module
here, registered in ``migrations()``. ``app.db.migrate`` applies what is pending at start-up;
``cropfollow server migrate`` does it by hand.
"""

from __future__ import annotations

from sqlite_utils.migrations import Migrations

from migrations import (
    m0001_core,
    m0002_link,
    m0003_models,
    m0004_people,
    m0005_outboxes,
    m0006_help_requests,
    m0007_update_states,
    m0008_clips,
)

SET_NAME = "cropfollow"
MODULES = (
    m0001_core,
    m0002_link,
    m0003_models,
    m0004_people,
    m0005_outboxes,
    m0006_help_requests,
    m0007_update_states,
    m0008_clips,
)


def migrations() -> Migrations:
    m = Migrations(SET_NAME)
    for module in MODULES:
        m(name=module.__name__.rsplit(".", 1)[-1])(module.apply)
    return m
