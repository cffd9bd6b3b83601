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
