"""Server-sent events over a real socket: fleet status, telemetry and interventions arrive."""

from __future__ import annotations

import json
import threading

import httpx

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
    # EventSource cannot set headers: the token may come as a query parameter
    url = f"{live.http}/api/v1/stream?topics=runs&access_token="
    assert httpx.get(url + "cft_wrong").status_code == 401
    with httpx.stream("GET", url + fleet.tokens["viewer"], timeout=10) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")


def test_each_topic_publishes_the_model_its_schema_names(fleet: Fleet, live: LiveServer) -> None:
    """Every event a tablet receives is its topic's message, field for field: validated by
    the model and dumped back it is the JSON that came over the socket."""
    from pydantic import TypeAdapter
    from websockets.sync.client import connect

    from app.schemas.stream import StreamMessage
    from app.services.broker import TOPICS
    from cropfollow.messages import PROTOCOL
    from tests.fleet import package_bytes

    api, robot = f"{live.http}/api/v1", fleet.auth("robot")
    got: list = []
    ready = threading.Event()
    url = f"{api}/stream?topics={','.join(TOPICS)}&max_events=40"
    reader = threading.Thread(
        target=_read_events, args=(url, fleet.auth("viewer"), 10, got, ready), daemon=True
    )
    reader.start()
    assert ready.wait(10), got
    with connect(
        f"{live.ws}/api/v1/robots/{fleet.robot_id}/link",
        additional_headers={"Authorization": robot["Authorization"]},
    ) as ws:  # fleet: online, then disconnected
        ws.send(json.dumps({"type": "hello", "protocol": PROTOCOL}))
        assert json.loads(ws.recv())["type"] == "welcome"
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
    # fleet: link up, link down, status; runs: started, ended; interventions: person, robot
    assert [seen.count(t) for t in ("fleet", "runs", "interventions")] == [3, 2, 2], seen
