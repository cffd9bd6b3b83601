"""The robot link over the WebSocket: hello/welcome, batches acknowledged, duplicates dropped
across reconnects, commands down with their acks visible to operators."""

from __future__ import annotations

import pytest
from starlette.websockets import WebSocketDisconnect

from app.db import now_utc
from cropfollow.messages import PROTOCOL
from tests.fleet import Fleet, LiveServer


def _telemetry(seq: int, run_id: str | None = None, d: float = 1.0) -> dict:
    return {
        "seq": seq,
        "time_utc": f"2026-12-13T10:00:{seq % 60:02d}Z",
        "body": {
            "kind": "telemetry",
            "run_id": run_id,
            "distance_along_row_m": d,
            "heading_deg": 1.5,
            "distance_ratio": 0.5,
        },
    }


def _connect(fleet: Fleet, key: str | None = None, robot_id: int | None = None):  # type: ignore[no-untyped-def]
    rid = fleet.robot_id if robot_id is None else robot_id
    return fleet.client.websocket_connect(
        f"/api/v1/robots/{rid}/link",
        headers={"Authorization": f"Bearer {key or fleet.robot_key}"},
    )


def _hello(ws) -> dict:  # type: ignore[no-untyped-def]
    ws.send_json({"type": "hello", "protocol": PROTOCOL, "agent_version": "test"})
    welcome = ws.receive_json()
    assert welcome["type"] == "welcome", welcome
    return welcome


def _count(fleet: Fleet, table: str) -> int:
    with fleet.db.read() as conn:
        return conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]


def test_batches_are_acked_and_duplicates_dropped_across_reconnects(fleet: Fleet) -> None:
    with _connect(fleet) as ws:
        assert _hello(ws)["stored_seq"] == 0
        ws.send_json({"type": "batch", "messages": [_telemetry(s) for s in range(1, 51)]})
        assert ws.receive_json() == {"type": "ack", "up_to_seq": 50, "stored": 50, "duplicates": 0}
    # the robot lost the ack of 41..50 and resends them, with new ones, on a new link
    with _connect(fleet) as ws:
        assert _hello(ws)["stored_seq"] == 50
        ws.send_json({"type": "batch", "messages": [_telemetry(s) for s in range(41, 81)]})
        assert ws.receive_json() == {"type": "ack", "up_to_seq": 80, "stored": 30, "duplicates": 10}
    # and the backlog endpoint dedupes against the same sequence numbers
    r = fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={"messages": [_telemetry(s) for s in range(75, 101)]},
    )
    assert r.json() == {"type": "ack", "up_to_seq": 100, "stored": 20, "duplicates": 6}
    assert _count(fleet, "telemetry") == 100
    with fleet.db.read() as conn:
        seqs = [r[0] for r in conn.execute("SELECT seq FROM telemetry ORDER BY seq")]
    assert seqs == list(range(1, 101))
    page = fleet.client.get(
        f"/api/v1/robots/{fleet.robot_id}/telemetry?limit=5", headers=fleet.auth("viewer")
    ).json()
    assert page["total"] == 100 and len(page["items"]) == 5


def test_a_bad_frame_stores_nothing_and_the_link_stays_up(fleet: Fleet) -> None:
    with _connect(fleet) as ws:
        _hello(ws)
        bad = [_telemetry(1), {**_telemetry(2), "body": {"kind": "status", "mode": "flying"}}]
        ws.send_json({"type": "batch", "messages": bad})
        err = ws.receive_json()
        assert (
            err["type"] == "error"
            and "nothing stored" in err["message"]
            and "mode" in err["message"]
        )
        ws.send_json({"type": "batch", "messages": [_telemetry(1)]})
        assert ws.receive_json()["stored"] == 1
    assert _count(fleet, "telemetry") == 1


def test_refused_links(fleet: Fleet) -> None:
    with pytest.raises(WebSocketDisconnect) as e, _connect(fleet, key="cfr_1_forged") as ws:
        ws.receive_json()
    assert e.value.code == 4401
    with (
        pytest.raises(WebSocketDisconnect) as e,
        _connect(fleet, robot_id=fleet.other_robot_id) as ws,
    ):
        ws.receive_json()
    assert e.value.code == 4403
    with _connect(fleet) as ws:
        ws.send_json({"type": "hello", "protocol": PROTOCOL + 1})
        assert "speaks protocol" in ws.receive_json()["message"]


def test_status_updates_the_robot_and_an_older_status_does_not_win(fleet: Fleet) -> None:
    status = {
        "kind": "status",
        "mode": "running",
        "battery_pct": 80,
        "model_version": "m1",
        "outbox_depth": 3,
    }
    with _connect(fleet) as ws:
        _hello(ws)
        ws.send_json(
            {
                "type": "batch",
                "messages": [
                    {"seq": 2, "time_utc": "2026-12-13T10:00:02Z", "body": status},
                    {
                        "seq": 1,
                        "time_utc": "2026-12-13T10:00:01Z",
                        "body": {**status, "mode": "idle", "battery_pct": 90},
                    },
                ],
            }
        )
        assert ws.receive_json()["stored"] == 2
        robot = fleet.client.get(
            f"/api/v1/robots/{fleet.robot_id}", headers=fleet.auth("viewer")
        ).json()
        assert robot["link"] == "online"
    assert (robot["mode"], robot["battery_pct"], robot["outbox_depth"]) == ("running", 80, 3)
    robots = fleet.client.get("/api/v1/robots", headers=fleet.auth("viewer")).json()["items"]
    never = next(r for r in robots if r["id"] == fleet.other_robot_id)
    assert never["link"] == "offline"  # never seen: shown, and shown offline


def test_commands_go_down_and_their_acks_come_back(fleet: Fleet) -> None:
    c, viewer = fleet.client, fleet.auth("viewer")
    field = c.post(
        "/api/v1/fields",
        headers=fleet.auth("agronomist"),
        json={"name": "north", "crop": "corn", "row_spacing_m": 0.76},
    ).json()
    # queued while the robot is away: a pause, then an e-stop, which must go first
    pause = c.post(
        f"/api/v1/robots/{fleet.robot_id}/commands",
        json={"name": "pause"},
        headers=fleet.auth("agronomist"),
    ).json()
    estop = c.post(
        f"/api/v1/robots/{fleet.robot_id}/estop", headers=fleet.auth("agronomist")
    ).json()
    assert pause["state"] == estop["state"] == "queued"
    with _connect(fleet) as ws:
        _hello(ws)
        first, second = ws.receive_json(), ws.receive_json()
        assert (first["id"], second["id"]) == (estop["id"], pause["id"])
        assert c.get(f"/api/v1/commands/{estop['id']}", headers=viewer).json()["state"] == "sent"
        ws.send_json(
            {
                "type": "batch",
                "messages": [
                    {
                        "seq": 1,
                        "time_utc": "2026-12-13T10:00:01Z",
                        "body": {"kind": "command_ack", "command_id": estop["id"], "state": "done"},
                    },
                    {
                        "seq": 2,
                        "time_utc": "2026-12-13T10:00:02Z",
                        "body": {
                            "kind": "command_ack",
                            "command_id": estop["id"],
                            "state": "received",
                        },
                    },
                ],
            }
        )
        ws.receive_json()
        assert c.get(f"/api/v1/commands/{estop['id']}", headers=viewer).json()["state"] == "done"
        # a run started while connected goes down at once, with its run id
        run = c.post(
            f"/api/v1/robots/{fleet.robot_id}/runs",
            headers=fleet.auth("agronomist"),
            json={"field_id": field["id"], "row": "12", "speed_mps": 0.5, "growth_stage": "late"},
        ).json()
        cmd = ws.receive_json()
        assert cmd["name"] == "start_run" and cmd["args"]["run_id"] == run["id"]
        ws.send_json(
            {
                "type": "batch",
                "messages": [
                    _telemetry(3, run["id"], 12.5),
                    {
                        "seq": 4,
                        "time_utc": "2026-12-13T10:00:04Z",
                        "body": {
                            "kind": "intervention",
                            "run_id": run["id"],
                            "distance_along_row_m": 12.5,
                            "cause": "stalk_contact",
                        },
                    },
                    {
                        "seq": 5,
                        "time_utc": "2026-12-13T10:00:05Z",
                        "body": {
                            "kind": "run_ended",
                            "run_id": run["id"],
                            "distance_driven_m": 30.0,
                            "end_reason": "completed",
                        },
                    },
                ],
            }
        )
        assert ws.receive_json()["stored"] == 3
    got = c.get(f"/api/v1/runs/{run['id']}", headers=viewer).json()
    assert (got["distance_m"], got["end_reason"], got["interventions"]) == (30.0, "completed", 1)
    audit = [
        a["action"] for a in c.get("/api/v1/audit", headers=fleet.auth("admin")).json()["items"]
    ]
    assert {"command.pause", "command.estop", "run.start"} <= set(audit)


def test_start_run_is_refused_while_another_runs(fleet: Fleet) -> None:
    c, agro = fleet.client, fleet.auth("agronomist")
    field = c.post(
        "/api/v1/fields", headers=agro, json={"name": "f", "crop": "corn", "row_spacing_m": 0.76}
    ).json()
    body = {"field_id": field["id"], "row": "1", "speed_mps": 0.5, "growth_stage": "early"}
    assert (
        c.post(f"/api/v1/robots/{fleet.robot_id}/runs", json=body, headers=agro).status_code == 201
    )
    r = c.post(f"/api/v1/robots/{fleet.robot_id}/runs", json=body, headers=agro)
    assert r.status_code == 409 and "stop it first" in r.text
    r = c.post(
        f"/api/v1/robots/{fleet.robot_id}/runs", json={**body, "field_id": 999}, headers=agro
    )
    assert r.status_code == 422 and "does not exist" in r.text
    assert _count(fleet, "runs") == 1


def test_a_new_link_replaces_the_old_one(fleet: Fleet) -> None:
    with _connect(fleet) as old:
        _hello(old)
        with _connect(fleet) as new:
            _hello(new)
            with pytest.raises(WebSocketDisconnect) as e:
                old.receive_json()
            assert e.value.code == 4409
            new.send_json({"type": "batch", "messages": [_telemetry(1)]})
            assert new.receive_json()["stored"] == 1


def test_an_intervention_for_an_unknown_run_is_kept_as_an_event(fleet: Fleet) -> None:
    r = fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={
            "messages": [
                {
                    "seq": 1,
                    "time_utc": "2026-12-13T10:00:00Z",
                    "body": {
                        "kind": "intervention",
                        "run_id": "nope",
                        "distance_along_row_m": 3.0,
                        "cause": "stalled",
                    },
                }
            ]
        },
    )
    assert r.json()["stored"] == 1
    events = fleet.client.get("/api/v1/events", headers=fleet.auth("viewer")).json()["items"]
    assert events[0]["name"] == "intervention_for_unknown_run" and '"nope"' in events[0]["detail"]
    assert _count(fleet, "interventions") == 0


def test_link_state_goes_stale_then_offline(fleet: Fleet) -> None:
    from datetime import UTC, datetime, timedelta

    from app.db import iso_utc

    def link_after(seconds: float) -> str:
        seen = iso_utc(datetime.now(UTC) - timedelta(seconds=seconds))
        with fleet.db.write() as conn:
            conn.execute("UPDATE robots SET last_seen_utc = ? WHERE id = ?", (seen, fleet.robot_id))
        return fleet.client.get(
            f"/api/v1/robots/{fleet.robot_id}", headers=fleet.auth("viewer")
        ).json()["link"]

    assert [link_after(s) for s in (1, 30, 600)] == ["online", "stale", "offline"]


def test_the_link_filter_counts_before_paging(fleet: Fleet) -> None:
    with fleet.db.write() as conn:
        conn.execute(
            "UPDATE robots SET last_seen_utc = ? WHERE id = ?", (now_utc(), fleet.other_robot_id)
        )
    page = fleet.client.get(
        "/api/v1/robots?link=online&limit=1", headers=fleet.auth("viewer")
    ).json()
    assert page["total"] == 1 and [r["name"] for r in page["items"]] == ["r2"]
    offline = fleet.client.get("/api/v1/robots?link=offline", headers=fleet.auth("viewer")).json()
    assert [r["name"] for r in offline["items"]] == ["r1"]


def test_acks_never_run_ahead_of_a_gap(fleet: Fleet) -> None:
    """A backlog that arrives before the messages it follows is stored, but the ack (what the
    robot may delete) stops below the gap until the gap is filled."""
    url, robot = f"/api/v1/robots/{fleet.robot_id}/batch", fleet.auth("robot")
    post = lambda seqs: fleet.client.post(  # noqa: E731
        url, headers=robot, json={"messages": [_telemetry(s) for s in seqs]}
    ).json()
    assert post(range(1, 11))["up_to_seq"] == 10
    ahead = post(range(21, 31))
    assert (ahead["up_to_seq"], ahead["stored"]) == (10, 10)
    with _connect(fleet) as ws:
        assert _hello(ws)["stored_seq"] == 10  # the robot must still send 11..20
    assert post(range(11, 21))["up_to_seq"] == 30
    assert _count(fleet, "telemetry") == 30


def test_a_binary_frame_gets_an_error_frame_and_the_link_stays_up(fleet: Fleet) -> None:
    with _connect(fleet) as ws:
        _hello(ws)
        ws.send_bytes(b'{"type": "batch"}')
        err = ws.receive_json()
        assert err["type"] == "error" and "binary frame" in err["message"]
        ws.send_json({"type": "batch", "messages": [_telemetry(1)]})
        assert ws.receive_json()["stored"] == 1


def test_a_seq_beyond_64_bits_gets_an_error_frame_and_the_link_stays_up(fleet: Fleet) -> None:
    with _connect(fleet) as ws:
        _hello(ws)
        ws.send_json({"type": "batch", "messages": [_telemetry(2**63)]})
        err = ws.receive_json()
        assert err["type"] == "error" and "nothing stored" in err["message"]
        ws.send_json({"type": "batch", "messages": [_telemetry(2**63 - 1)]})
        assert ws.receive_json()["stored"] == 1
    r = fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={"messages": [_telemetry(2**64)]},
    )
    assert r.status_code == 422


@pytest.mark.parametrize("key", ["cfr_\u00b2_x", "cfr_" + "9" * 30 + "_x", "cfr_\u0663_x"])
def test_an_odd_robot_key_is_a_401_never_a_500(fleet: Fleet, key: str) -> None:
    """A superscript or Arabic-Indic digit is a digit to str.isdigit but not to int(); 30
    digits overflow SQLite's INTEGER: neither is a robot key."""
    from urllib.parse import quote

    with (
        pytest.raises(WebSocketDisconnect) as e,
        fleet.client.websocket_connect(
            f"/api/v1/robots/{fleet.robot_id}/link?key={quote(key)}"
        ) as ws,
    ):
        ws.receive_json()
    assert e.value.code == 4401
    try:  # HTTP headers reach the server as latin-1 text; "\u0663" cannot be sent in one
        header = f"Bearer {key}".encode("latin-1")
    except UnicodeEncodeError:
        return
    r = fleet.client.get("/api/v1/robots", headers={"Authorization": header})  # type: ignore[dict-item]
    assert r.status_code == 401, r.text


def test_the_backlog_endpoint_checks_the_key_before_reading_the_body(
    fleet: Fleet, live: LiveServer
) -> None:
    """A body declared at the route's limit with a bad key: the 401 comes while the client
    has sent 2 bytes of it (the old route read and parsed it all first); a body declared
    over the limit is refused with 413 before it is read, whoever sends it."""
    import socket

    from cropfollow.messages import MAX_BATCH_BYTES as MAX_BATCH_BODY_BYTES

    def answer(key: str, declared: int) -> str:
        with socket.create_connection(("127.0.0.1", live.port), timeout=10) as s:
            s.sendall(
                (
                    f"POST /api/v1/robots/{fleet.robot_id}/batch HTTP/1.1\r\n"
                    f"Host: x\r\nAuthorization: Bearer {key}\r\n"
                    f'Content-Type: application/json\r\nContent-Length: {declared}\r\n\r\n{{"'
                ).encode()
            )
            return s.recv(4096).decode(errors="replace")  # times out if the server waits

    assert answer("cfr_1_forged", MAX_BATCH_BODY_BYTES).startswith("HTTP/1.1 401")
    assert answer(fleet.robot_key, MAX_BATCH_BODY_BYTES + 1).startswith("HTTP/1.1 413")


def test_an_estop_while_connected_goes_down_once_ahead_of_the_database(fleet: Fleet) -> None:
    """The route hands the e-stop to the live link; the link's own read of the database
    must not send it a second time."""
    c, agronomist, viewer = fleet.client, fleet.auth("agronomist"), fleet.auth("viewer")
    with _connect(fleet) as ws:
        _hello(ws)
        estop = c.post(f"/api/v1/robots/{fleet.robot_id}/estop", headers=agronomist).json()
        assert ws.receive_json()["id"] == estop["id"]
        pause = c.post(
            f"/api/v1/robots/{fleet.robot_id}/commands", json={"name": "pause"}, headers=agronomist
        ).json()
        assert ws.receive_json()["id"] == pause["id"]  # not the e-stop again
        assert c.get(f"/api/v1/commands/{estop['id']}", headers=viewer).json()["state"] == "sent"
    with _connect(fleet) as ws:  # a new link resends what was sent but never acknowledged
        _hello(ws)
        again = {ws.receive_json()["id"], ws.receive_json()["id"]}
        assert again == {estop["id"], pause["id"]}
