"""Outbox epochs: sequence numbers are counted per (robot, outbox id), so a robot whose
outbox starts again at 1 (a reflash, a new SD card) is heard rather than acked as
duplicates; the same outbox with a new key continues; an older copy of an outbox (restored
from a backup) has what the server already stored dropped as duplicates and what it makes
after the welcome stored; a robot that names no outbox keeps its legacy sequence."""

from __future__ import annotations

import asyncio
import shutil
import sqlite3
import threading
from pathlib import Path

import httpx

from app.db import migrate
from app.security import keyed_hash
from app.services.ingest import Sender, ingest
from cropfollow.messages import PROTOCOL, Envelope, EventBody, StatusBody, TelemetryBody
from robot_agent.link import LinkClient, Outbox
from tests.fleet import SECRET, Fleet, LiveServer
from tests.waiting import until


def _telemetry(seq: int) -> dict:
    return {
        "seq": seq,
        "time_utc": "2026-12-13T10:00:00Z",
        "body": {"kind": "telemetry", "heading_deg": float(seq)},
    }


def _hello(ws, outbox_id: str | None) -> int:  # type: ignore[no-untyped-def]
    hello = {"type": "hello", "protocol": PROTOCOL}
    if outbox_id is not None:
        hello["outbox_id"] = outbox_id
    ws.send_json(hello)
    welcome = ws.receive_json()
    assert welcome["type"] == "welcome", welcome
    return int(welcome["stored_seq"])


def _send(ws, seqs: range) -> dict:  # type: ignore[no-untyped-def]
    ws.send_json({"type": "batch", "messages": [_telemetry(s) for s in seqs]})
    return ws.receive_json()


def _link(fleet: Fleet, key: str | None = None):  # type: ignore[no-untyped-def]
    return fleet.client.websocket_connect(
        f"/api/v1/robots/{fleet.robot_id}/link",
        headers={"Authorization": f"Bearer {key or fleet.robot_key}"},
    )


def _count(fleet: Fleet, sql: str) -> int:
    with fleet.db.read() as conn:
        return int(conn.execute(sql).fetchone()[0])


def test_a_new_outbox_is_a_new_sequence(fleet: Fleet) -> None:
    with _link(fleet) as ws:
        assert _hello(ws, "old-sd-card-0001") == 0
        assert _send(ws, range(1, 11))["up_to_seq"] == 10
    with _link(fleet) as ws:  # reflashed: a new outbox, numbering from 1 again
        assert _hello(ws, "new-sd-card-0002") == 0
        ack = _send(ws, range(1, 6))
        assert (ack["up_to_seq"], ack["stored"], ack["duplicates"]) == (5, 5, 0)
    assert _count(fleet, "SELECT COUNT(*) FROM telemetry") == 15
    robot = fleet.client.get(f"/api/v1/robots/{fleet.robot_id}", headers=fleet.auth("viewer"))
    assert robot.json()["stored_seq"] == 5  # the outbox it was last heard from


def test_the_same_outbox_with_a_new_key_continues(fleet: Fleet) -> None:
    with _link(fleet) as ws:
        _hello(ws, "outbox-abcdef01")
        _send(ws, range(1, 11))
    new = fleet.client.post(f"/api/v1/robots/{fleet.robot_id}/key", headers=fleet.auth("admin"))
    key = new.json()["key"]
    with _link(fleet, key) as ws:
        assert _hello(ws, "outbox-abcdef01") == 10
        ack = _send(ws, range(9, 13))  # 9, 10 resent (their ack was lost), 11, 12 new
        assert (ack["up_to_seq"], ack["stored"], ack["duplicates"]) == (12, 2, 2)
    # the backlog endpoint names the outbox the same way
    r = fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/batch",
        headers={"Authorization": f"Bearer {key}"},
        json={"outbox_id": "outbox-abcdef01", "messages": [_telemetry(s) for s in (12, 13)]},
    )
    assert (r.json()["up_to_seq"], r.json()["duplicates"]) == (13, 1)


def test_a_robot_that_names_no_outbox_keeps_its_legacy_sequence(fleet: Fleet) -> None:
    with _link(fleet) as ws:
        assert _hello(ws, None) == 0
        _send(ws, range(1, 6))
    r = fleet.client.post(  # the backlog endpoint without outbox_id: the same legacy sequence
        f"/api/v1/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={"messages": [_telemetry(s) for s in range(4, 8)]},
    )
    assert (r.json()["up_to_seq"], r.json()["stored"], r.json()["duplicates"]) == (7, 2, 2)
    with _link(fleet) as ws:
        assert _hello(ws, None) == 7
        assert "outbox" in _send_other_outbox(ws)["message"]


def _send_other_outbox(ws) -> dict:  # type: ignore[no-untyped-def]
    ws.send_json({"type": "batch", "outbox_id": "another-outbox", "messages": [_telemetry(8)]})
    return ws.receive_json()


def test_the_legacy_sequence_survives_the_migration(tmp_path: Path) -> None:
    """Rows stored before outbox ids become the legacy outbox's: resent, they are duplicates."""
    db = tmp_path / "old.db"
    migrate(db, stop_before="m0005_outboxes")
    with sqlite3.connect(db) as conn:
        conn.execute(
            "INSERT INTO robots (id, name, key_hash, created_utc, stored_seq) "
            "VALUES (1, 'r', ?, 't', 3)",
            (keyed_hash(SECRET, "cfr_1_k"),),
        )
        conn.executemany("INSERT INTO received (robot_id, seq) VALUES (1, ?)", [(1,), (2,), (3,)])
    migrate(db)
    from app.db import Database

    database = Database(db)
    try:
        envelopes = [Envelope.model_validate(_telemetry(s)) for s in (2, 3, 4)]
        result = ingest(database, Sender(1, keyed_hash(SECRET, "cfr_1_k")), envelopes)
        assert (result.up_to_seq, result.stored, result.duplicates) == (4, 1, 2)
    finally:
        database.close()


class _Running:
    def __init__(self, client: LinkClient) -> None:
        self.client, self.loop, self.stop = client, asyncio.new_event_loop(), asyncio.Event()
        self.thread = threading.Thread(
            target=lambda: self.loop.run_until_complete(client.run(self.stop)), daemon=True
        )

    def __enter__(self) -> _Running:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(10)


def _drain(live: LiveServer, fleet: Fleet, outbox: Outbox) -> LinkClient:
    client = LinkClient(live.ws, fleet.robot_id, fleet.robot_key, outbox)
    with _Running(client):
        until(lambda: client.connects >= 1 and outbox.depth() == 0, what="the outbox to drain")
    return client


def test_a_reflashed_robots_help_status_and_error_event_arrive(
    fleet: Fleet, live: LiveServer, tmp_path: Path
) -> None:
    old = Outbox(tmp_path / "old.db")
    old.put_many([StatusBody(mode="running")] + [TelemetryBody() for _ in range(5)])
    _drain(live, fleet, old)
    old.close()
    new = Outbox(tmp_path / "reflashed.db")  # a new SD card: a new file, a new id
    assert new.outbox_id and new.outbox_id != old.outbox_id
    assert new.put_many(
        [StatusBody(mode="help"), EventBody(level="error", name="lidar_fault")]
    ) == [
        1,
        2,
    ]
    _drain(live, fleet, new)
    robot = httpx.get(
        f"{live.http}/api/v1/robots/{fleet.robot_id}", headers=fleet.auth("viewer")
    ).json()
    events = httpx.get(f"{live.http}/api/v1/events", headers=fleet.auth("viewer")).json()
    assert robot["mode"] == "help"
    assert [e["name"] for e in events["items"]] == ["lidar_fault"]


def test_an_outbox_restored_from_a_backup(fleet: Fleet, live: LiveServer, tmp_path: Path) -> None:
    """The backup's messages the server already stored are dropped as duplicates (they are
    the same messages); the robot then numbers new messages past the server's stored seq,
    says that it was restored (an ``outbox_restored`` event), and they are stored."""
    path = tmp_path / "outbox.db"
    outbox = Outbox(path)
    outbox.put_many([TelemetryBody(heading_deg=float(k)) for k in range(1, 4)])  # 1..3
    source, backup = sqlite3.connect(path), sqlite3.connect(tmp_path / "backup.db")
    source.backup(backup)  # taken while 1..3 were still pending
    source.close()
    backup.close()
    _drain(live, fleet, outbox)
    outbox.put_many([TelemetryBody(heading_deg=float(k)) for k in range(4, 7)])  # 4..6
    _drain(live, fleet, outbox)
    outbox.close()
    shutil.copy(tmp_path / "backup.db", path)  # the card is restored from the backup
    for side in ("outbox.db-wal", "outbox.db-shm"):  # the card holds the backup's files only
        (tmp_path / side).unlink(missing_ok=True)
    restored = Outbox(path)
    assert restored.outbox_id == outbox.outbox_id and restored.depth() == 3
    client = LinkClient(live.ws, fleet.robot_id, fleet.robot_key, restored)
    with _Running(client):
        until(lambda: client.connects >= 1)
        assert restored.put(TelemetryBody(heading_deg=7.0)) == 8  # 7: the outbox_restored event
        until(lambda: restored.depth() == 0)
    with fleet.db.read() as conn:
        headings = [r[0] for r in conn.execute("SELECT heading_deg FROM telemetry ORDER BY seq")]
        event = conn.execute("SELECT name, detail FROM events").fetchone()
    assert headings == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]  # nothing twice, nothing lost
    assert event["name"] == "outbox_restored" and '"stored_seq": 6' in event["detail"]
