"""Server-sent events over a real socket: fleet status, telemetry and interventions arrive."""

from __future__ import annotations

import json
import threading

import httpx
import pytest

from tests.fleet import Fleet, LiveServer


def _read_events(url: str, headers: dict, n: int, out: list, ready: threading.Event) -> None:
    with httpx.stream("GET", url, headers=headers, timeout=10) as r:
        out.append(r.status_code)
        event = None
        for line in r.iter_lines():
            if line.startswith(": connected"):
                ready.set()
            elif line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event:
                out.append((event, json.loads(line[6:])))
                if len(out) > n:
                    return


def test_tablet_stream_sees_status_telemetry_and_interventions(
    fleet: Fleet, live: LiveServer
) -> None:
    got: list = []
    ready = threading.Event()
    url = (
        f"{live.http}/api/v1/stream?topics=fleet,telemetry:{fleet.robot_id},interventions"
        "&max_events=3"
    )
    reader = threading.Thread(
        target=_read_events, args=(url, fleet.auth("viewer"), 3, got, ready), daemon=True
    )
    reader.start()
    assert ready.wait(10), got
    r = httpx.post(
        f"{live.http}/api/v1/robots/{fleet.robot_id}/batch",
        headers=fleet.auth("robot"),
        json={
            "messages": [
                {
                    "seq": 1,
                    "time_utc": "2026-12-13T10:00:00Z",
                    "body": {"kind": "status", "mode": "running", "battery_pct": 71},
                },
                {
                    "seq": 2,
                    "time_utc": "2026-12-13T10:00:01Z",
                    "body": {"kind": "telemetry", "heading_deg": -2.5},
                },
                {
                    "seq": 3,
                    "time_utc": "2026-12-13T10:00:01Z",  # other robots' are not sent
                    "body": {"kind": "event", "name": "boot"},
                },
            ]
        },
    )
    assert r.status_code == 200, r.text
    field = httpx.post(
        f"{live.http}/api/v1/fields",
        headers=fleet.auth("agronomist"),
        json={"name": "n", "crop": "corn", "row_spacing_m": 0.76},
    ).json()
    run = httpx.post(
        f"{live.http}/api/v1/robots/{fleet.robot_id}/runs",
        headers=fleet.auth("agronomist"),
        json={"field_id": field["id"], "row": "3", "speed_mps": 0.5, "growth_stage": "late"},
    ).json()
    httpx.post(
        f"{live.http}/api/v1/runs/{run['id']}/interventions",
        headers=fleet.auth("agronomist"),
        json={"distance_along_row_m": 4.0, "note": "leaf over lens"},
    )
    reader.join(10)
    assert got[0] == 200
    events = got[1:]
    assert [e for e, _ in events] == ["fleet", f"telemetry:{fleet.robot_id}", "interventions"]
    assert events[0][1]["battery_pct"] == 71 and events[1][1]["heading_deg"] == -2.5
    assert events[2][1]["note"] == "leaf over lens"


def test_stream_refuses_unknown_topics_and_strangers(fleet: Fleet, live: LiveServer) -> None:
    r = httpx.get(f"{live.http}/api/v1/stream?topics=weather", headers=fleet.auth("viewer"))
    assert r.status_code == 422 and "unknown topic" in r.text
    assert httpx.get(f"{live.http}/api/v1/stream").status_code == 401
    with httpx.stream(
        "GET", f"{live.http}/api/v1/stream?topics=runs", headers=fleet.auth("viewer"), timeout=10
    ) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    assert httpx.get(f"{live.http}/api/v1/stream?topics=runs&ticket=cfs_wrong").status_code == 401


def test_each_topic_publishes_the_model_its_schema_names(fleet: Fleet, live: LiveServer) -> None:
    """Every event a tablet receives is its topic's message, field for field: validated by
    the model and dumped back it is the JSON that came over the socket."""
    from pydantic import TypeAdapter
    from websockets.sync.client import connect

    from app.schemas.stream import StreamMessage
    from app.services.broker import TOPICS
    from cropfollow.messages import PROTOCOL
    from tests.app.test_camera import show_a_preview
    from tests.fleet import package_bytes

    api, robot = f"{live.http}/api/v1", fleet.auth("robot")
    got: list = []
    ready = threading.Event()
    url = f"{api}/stream?topics={','.join(TOPICS)}&max_events=40"
    reader = threading.Thread(
        target=_read_events, args=(url, fleet.auth("viewer"), 14, got, ready), daemon=True
    )
    reader.start()
    assert ready.wait(10), got
    with connect(
        f"{live.ws}/api/v1/robots/{fleet.robot_id}/link",
        additional_headers={"Authorization": robot["Authorization"]},
    ) as ws:  # fleet: online, then disconnected
        ws.send(json.dumps({"type": "hello", "protocol": PROTOCOL}))
        assert json.loads(ws.recv())["type"] == "welcome"
        show_a_preview(ws, api, fleet)  # camera: a watched robot's preview
    admin, agronomist = fleet.auth("admin"), fleet.auth("agronomist")
    field = httpx.post(
        f"{api}/fields",
        headers=agronomist,
        json={"name": "f", "crop": "corn", "row_spacing_m": 0.76},
    ).json()
    run = httpx.post(  # commands (start_run) and runs
        f"{api}/robots/{fleet.robot_id}/runs",
        headers=agronomist,
        json={"field_id": field["id"], "row": "1", "speed_mps": 0.5, "growth_stage": "late"},
    ).json()
    httpx.post(  # interventions, logged by a person
        f"{api}/runs/{run['id']}/interventions",
        headers=agronomist,
        json={"distance_along_row_m": 1},
    )
    bodies = [
        {"kind": "status", "mode": "running", "run_id": run["id"], "battery_pct": 80},
        {"kind": "telemetry", "run_id": run["id"], "heading_deg": 1.5, "safety": "nominal"},
        {
            "kind": "intervention",
            "run_id": run["id"],
            "distance_along_row_m": 2,
            "cause": "stalled",
        },
        {  # help: asked, then ended unanswered with the run (an intervention too)
            "kind": "help_request",
            "run_id": run["id"],
            "help_id": "h1",
            "distance_along_row_m": 2.5,
            "cause": "stalk_contact",
            "reason": "touched a stalk at 2.5 m: put it back in the lane",
        },
        {
            "kind": "run_ended",
            "run_id": run["id"],
            "distance_driven_m": 3,
            "end_reason": "completed",
        },
    ]
    r = httpx.post(
        f"{api}/robots/{fleet.robot_id}/batch",
        headers=robot,
        json={
            "messages": [
                {"seq": k, "time_utc": "2026-12-13T10:00:00Z", "body": b}
                for k, b in enumerate(bodies, 1)
            ]
        },
    )
    assert r.status_code == 200, r.text
    octet = {**admin, "Content-Type": "application/octet-stream"}
    assert (
        httpx.post(
            f"{api}/models", headers=octet, content=package_bytes(fleet.signing_key, "v1")
        ).status_code
        == 201
    )
    r = httpx.post(
        f"{api}/rollouts", headers=admin, json={"version": "v1", "stages": [[fleet.robot_id]]}
    )
    assert r.status_code == 201, r.text  # rollouts
    reader.join(10)
    assert got[0] == 200
    adapter = TypeAdapter(StreamMessage)
    for event, data in got[1:]:
        message = adapter.validate_python({"event": event, "data": data})
        assert adapter.dump_python(message, mode="json")["data"] == data, event
    seen = [event.partition(":")[0] for event, _ in got[1:]]
    assert set(seen) == set(TOPICS), seen
    # fleet: link up, link down, status; runs: started, ended; interventions: person, robot,
    # the help request ended unanswered; help: asked, ended
    counts = [seen.count(t) for t in ("fleet", "runs", "interventions", "help")]
    assert counts == [3, 2, 3, 2], seen


def _open(url: str, headers: dict | None = None) -> tuple[int, str]:
    """Read a stream to its end (or 10 s); its status and text."""
    with httpx.stream("GET", url, headers=headers or {}, timeout=10) as r:
        return r.status_code, "".join(r.iter_text())


def _closing_event(text: str) -> dict:
    lines = text.splitlines()
    assert "event: closed" in lines, text
    return json.loads(lines[lines.index("event: closed") + 1][6:])


def _expire_in(fleet: Fleet, role: str, seconds: float) -> None:
    """Set the expiry of ``role``'s token (Settings.token_ttl_s is at least 60 s)."""
    from datetime import UTC, datetime, timedelta

    from app.db import iso_utc
    from app.security import keyed_hash
    from tests.fleet import SECRET

    with fleet.db.write() as conn:
        conn.execute(
            "UPDATE tokens SET expires_utc = ? WHERE hash = ?",
            (
                iso_utc(datetime.now(UTC) + timedelta(seconds=seconds)),
                keyed_hash(SECRET, fleet.tokens[role]),
            ),
        )


def test_a_stream_ends_when_its_token_expires(fleet: Fleet, live: LiveServer) -> None:
    import time

    _expire_in(fleet, "viewer", 1.5)
    t0 = time.monotonic()
    status, text = _open(f"{live.http}/api/v1/stream?topics=fleet", fleet.auth("viewer"))
    assert status == 200 and "expired" in _closing_event(text)["reason"]
    assert time.monotonic() - t0 < 8  # within RECHECK_S of the expiry, not at a keep-alive


def test_a_disabled_users_stream_is_closed(fleet: Fleet, live: LiveServer) -> None:
    got: list = []
    ready = threading.Event()

    def read() -> None:
        url = f"{live.http}/api/v1/stream?topics=fleet"
        with httpx.stream("GET", url, headers=fleet.auth("viewer"), timeout=10) as r:
            text = ""
            for chunk in r.iter_text():
                text += chunk
                ready.set()  # the first chunk is ": connected": the stream is open
            got.append((r.status_code, text))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert ready.wait(10)
    with fleet.db.read() as conn:
        viewer = conn.execute("SELECT id FROM users WHERE name = 'viewer'").fetchone()[0]
    r = httpx.patch(
        f"{live.http}/api/v1/users/{viewer}", headers=fleet.auth("admin"), json={"disabled": True}
    )
    assert r.status_code == 200, r.text
    reader.join(10)
    assert got, "the stream stayed open after its user was disabled"
    status, text = got[0]
    # disabling a user revokes their tokens too: either reason ends the stream
    assert status == 200 and _closing_event(text)["reason"], text


def test_a_stream_ticket_works_once_for_its_topics(fleet: Fleet, live: LiveServer) -> None:
    api = f"{live.http}/api/v1"

    def ticket(topics: str = "runs,fleet") -> str:
        r = httpx.post(
            f"{api}/stream/ticket", headers=fleet.auth("viewer"), json={"topics": topics}
        )
        assert r.status_code == 201 and r.headers["cache-control"] == "no-store", r.text
        return r.json()["ticket"]

    t = ticket()
    with httpx.stream("GET", f"{api}/stream?topics=runs&ticket={t}", timeout=10) as r:
        assert r.status_code == 200  # fewer topics than the ticket names
    again = httpx.get(f"{api}/stream?topics=runs&ticket={t}")
    assert again.status_code == 401 and "already used" in again.text
    other = httpx.get(f"{api}/stream?topics=commands&ticket={ticket()}")
    assert other.status_code == 401 and "not commands" in other.text
    # a ticket is not an access token: no other route takes it
    assert (
        httpx.get(f"{api}/me", headers={"Authorization": f"Bearer {ticket()}"}).status_code == 401
    )
    # and the bearer token itself no longer goes in a URL
    url_token = httpx.get(f"{api}/stream?topics=runs&access_token={fleet.tokens['viewer']}")
    assert url_token.status_code == 401 and "ticket" in url_token.text
    robot = httpx.post(f"{api}/stream/ticket", headers=fleet.auth("robot"), json={})
    assert robot.status_code == 403


def test_a_stream_ticket_expires() -> None:
    from app.services.tickets import StreamTickets, TicketError

    now = [0.0]
    tickets = StreamTickets(ttl_s=30.0, clock=lambda: now[0])
    t = tickets.issue("s" * 32, 1, "hash", {"fleet"})
    now[0] = 30.0
    with pytest.raises(TicketError, match="expired"):
        tickets.redeem("s" * 32, t, {"fleet"})
    fresh = tickets.issue("s" * 32, 1, "hash", {"fleet"})
    now[0] = 59.0
    assert tickets.redeem("s" * 32, fresh, {"fleet"}).user_id == 1


def test_a_tickets_stream_ends_with_the_sign_in_it_came_from(
    fleet: Fleet, live: LiveServer
) -> None:
    api = f"{live.http}/api/v1"
    t = httpx.post(f"{api}/stream/ticket", headers=fleet.auth("viewer"), json={}).json()["ticket"]
    _expire_in(fleet, "viewer", 1.5)
    status, text = _open(f"{api}/stream?topics=fleet&ticket={t}")
    assert status == 200 and "expired" in _closing_event(text)["reason"]
