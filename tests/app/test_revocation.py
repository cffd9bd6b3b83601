"""A robot's credentials hold only while they are its: a new key or a disabled robot ends
its open link at once, with a close code that says why, and nothing more it sends is stored
or sent to it. Over a live server, as a robot's link runs."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from app.db import Database
from app.security import keyed_hash
from app.services.ingest import RevokedError, Sender, ingest
from app.services.links import CLOSE_FORBIDDEN, CLOSE_UNAUTHORISED
from cropfollow.messages import PROTOCOL, Envelope
from tests.fleet import SECRET, Fleet, LiveServer


def _telemetry(seq: int) -> dict:
    return {
        "seq": seq,
        "time_utc": "2026-12-13T10:00:00Z",
        "body": {"kind": "telemetry", "heading_deg": 1.0},
    }


@contextmanager
def _link(live: LiveServer, fleet: Fleet, key: str | None = None) -> Iterator[ClientConnection]:
    with connect(
        f"{live.ws}/api/v1/robots/{fleet.robot_id}/link",
        additional_headers={"Authorization": f"Bearer {key or fleet.robot_key}"},
        open_timeout=10,
    ) as ws:
        ws.send(json.dumps({"type": "hello", "protocol": PROTOCOL}))
        assert json.loads(ws.recv(10))["type"] == "welcome"
        yield ws


def _stored(fleet: Fleet) -> int:
    with fleet.db.read() as conn:
        return int(conn.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0])


def _closed(ws: ClientConnection) -> tuple[int, str]:
    """The close the server sent, once what it sent before is read (no command may come)."""
    with pytest.raises(ConnectionClosed) as closed:
        while True:
            frame = json.loads(ws.recv(10))
            assert frame["type"] != "command", f"a command went down a revoked link: {frame}"
    assert closed.value.rcvd is not None, "the server did not close the link"
    return closed.value.rcvd.code, closed.value.rcvd.reason


def _estop(live: LiveServer, fleet: Fleet) -> dict:
    r = httpx.post(
        f"{live.http}/api/v1/robots/{fleet.robot_id}/estop", headers=fleet.auth("agronomist")
    )
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.parametrize(
    ("revoke", "code", "words"),
    [
        ("key", CLOSE_UNAUTHORISED, "new key"),
        ("disable", CLOSE_FORBIDDEN, "disabled"),
    ],
)
def test_revoking_a_robot_closes_its_link_at_once(
    fleet: Fleet, live: LiveServer, revoke: str, code: int, words: str
) -> None:
    api, admin = f"{live.http}/api/v1", fleet.auth("admin")
    with _link(live, fleet) as ws:
        ws.send(json.dumps({"type": "batch", "messages": [_telemetry(1)]}))
        assert json.loads(ws.recv(10))["type"] == "ack"
        if revoke == "key":
            r = httpx.post(f"{api}/robots/{fleet.robot_id}/key", headers=admin)
        else:
            r = httpx.patch(
                f"{api}/robots/{fleet.robot_id}", headers=admin, json={"disabled": True}
            )
        assert r.status_code == 200, r.text
        estop = _estop(live, fleet)  # pressed after the revocation: never sent on this link
        assert _closed(ws) == (code, _closed_reason(words))
        with pytest.raises(ConnectionClosed):  # nothing more is read from it either
            ws.send(json.dumps({"type": "batch", "messages": [_telemetry(2)]}))
            ws.recv(5)
    assert _stored(fleet) == 1
    got = httpx.get(f"{api}/commands/{estop['id']}", headers=fleet.auth("viewer")).json()
    assert got["state"] == "queued"  # waits for the robot's next (authorised) link
    r = httpx.post(  # and the old key over the backlog endpoint
        f"{api}/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={"messages": [_telemetry(3)]},
    )
    assert r.status_code == 401 and _stored(fleet) == 1


def _closed_reason(words: str) -> str:
    return {
        "new key": "this robot was issued a new key: reconnect with it",
        "disabled": "robot r1 was disabled by an administrator",
    }[words]


def test_a_revocation_made_outside_the_server_stops_the_next_batch(
    fleet: Fleet, live: LiveServer
) -> None:
    """Disabled straight in the database (as the CLI would, beside the server): the server
    learns of it only by re-checking, which it does in the transaction of every batch."""
    with _link(live, fleet) as ws:
        with fleet.db.write() as conn:
            conn.execute("UPDATE robots SET disabled = 1 WHERE id = ?", (fleet.robot_id,))
        ws.send(json.dumps({"type": "batch", "messages": [_telemetry(1)]}))
        assert _closed(ws) == (CLOSE_FORBIDDEN, "robot r1 is disabled")
    assert _stored(fleet) == 0


def test_a_revocation_outside_the_server_closes_an_idle_link(
    fleet: Fleet, live: LiveServer
) -> None:
    """An idle link re-reads its key every RECHECK_S: a key replaced in the database (the
    CLI) closes it too, and what is queued for the robot stays queued."""
    with _link(live, fleet) as ws:
        with fleet.db.write() as conn:
            conn.execute("UPDATE robots SET key_hash = 'x' WHERE id = ?", (fleet.robot_id,))
        assert _closed(ws)[0] == CLOSE_UNAUTHORISED


def test_ingest_rechecks_the_key_in_its_own_transaction(fleet: Fleet) -> None:
    """A batch whose key was replaced after it was authenticated stores nothing."""
    db: Database = fleet.db
    stale = Sender(fleet.robot_id, keyed_hash(SECRET, fleet.robot_key))
    envelopes = [Envelope.model_validate(_telemetry(1))]
    assert ingest(db, stale, envelopes).stored == 1
    r = fleet.client.post(f"/api/v1/robots/{fleet.robot_id}/key", headers=fleet.auth("admin"))
    assert r.status_code == 200
    with pytest.raises(RevokedError) as e:
        ingest(db, stale, [Envelope.model_validate(_telemetry(2))])
    assert e.value.closing.code == CLOSE_UNAUTHORISED
    fresh = Sender(fleet.robot_id, keyed_hash(SECRET, r.json()["key"]))
    assert ingest(db, fresh, [Envelope.model_validate(_telemetry(2))]).stored == 1
    with sqlite3.connect(fleet.settings.db) as conn:
        assert conn.execute("SELECT COUNT(*) FROM telemetry").fetchone()[0] == 2


def test_the_new_key_connects_and_gets_the_queued_estop(fleet: Fleet, live: LiveServer) -> None:
    with _link(live, fleet) as ws:
        r = httpx.post(
            f"{live.http}/api/v1/robots/{fleet.robot_id}/key", headers=fleet.auth("admin")
        )
        estop = _estop(live, fleet)
        _closed(ws)
    with _link(live, fleet, key=r.json()["key"]) as ws:
        cmd = json.loads(ws.recv(10))
        assert (cmd["type"], cmd["id"]) == ("command", estop["id"])
