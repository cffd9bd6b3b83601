"""Bounded input: body sizes per route (413 before reading), bounded strings and objects on
the wire and the API, no NaN or infinity in or out, safe model versions."""

from __future__ import annotations

import json
import socket
import time
from typing import Any
from urllib.parse import quote

import pytest

from cropfollow.messages import MAX_BATCH_BYTES, MAX_OBJECT_BYTES, PROTOCOL
from tests.fleet import Fleet, LiveServer, package_bytes

MiB = 1024 * 1024


def _strict(text: str) -> Any:
    """JSON as a browser's JSON.parse reads it: NaN and Infinity are not JSON."""

    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def _raw(port: int, head: str, body_chunks: list[bytes] = (), timeout_s: float = 10.0) -> str:  # type: ignore[assignment]
    """Send ``head`` (request line and headers) and ``body_chunks``; the status line and
    what follows, as far as the server sends before closing."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(head.encode() + b"\r\n")
        try:
            for chunk in body_chunks:
                s.sendall(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed before the whole body went
        answer = b""
        while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
            try:
                more = s.recv(65536)
            except ConnectionResetError:
                break
            if not more:
                break
            answer += more
    return answer.decode(errors="replace")


def _head(method: str, path: str, headers: dict[str, str]) -> str:
    lines = [
        f"{method} {path} HTTP/1.1",
        "Host: 127.0.0.1",
        *(f"{k}: {v}" for k, v in headers.items()),
    ]
    return "\r\n".join(lines) + "\r\n"


# -- body sizes --------------------------------------------------------------------------------


def test_a_100_mib_content_length_is_refused_from_the_headers(
    fleet: Fleet, live: LiveServer
) -> None:
    """Only the headers go: a server that read the body first would wait for 100 MiB that
    never comes (and time out here) instead of answering at once."""
    for path, auth in (
        (f"/api/v1/robots/{fleet.robot_id}/batch", fleet.auth("robot")),
        (f"/api/v1/robots/{fleet.robot_id}/batch", {}),  # anonymous: 413 too, nothing read
        ("/api/v1/fields", fleet.auth("agronomist")),
        ("/api/v1/models", fleet.auth("admin")),  # over the 200 MiB upload limit
    ):
        size = 300 * MiB if path.endswith("models") else 100 * MiB
        t0 = time.monotonic()
        answer = _raw(
            live.port,
            _head(
                "POST",
                path,
                {**auth, "Content-Type": "application/json", "Content-Length": str(size)},
            ),
            timeout_s=5.0,
        )
        took_s = time.monotonic() - t0
        assert answer.startswith("HTTP/1.1 413"), answer[:300]
        assert took_s < 3.0, took_s
        detail = _strict(answer.split("\r\n\r\n", 1)[1])["detail"]
        assert str(size) in detail and "limit" in detail


def test_a_chunked_body_is_cut_off_at_the_limit(fleet: Fleet, live: LiveServer) -> None:
    chunk = b"[" + b"0," * (64 * 1024)  # 128 KiB a chunk of an endless JSON array
    chunks = [b"%x\r\n%s\r\n" % (len(chunk), chunk)] * 12  # 1.5 MiB: over the 1 MiB JSON limit
    answer = _raw(
        live.port,
        _head(
            "POST",
            "/api/v1/fields",
            {
                **fleet.auth("agronomist"),
                "Content-Type": "application/json",
                "Transfer-Encoding": "chunked",
            },
        ),
        chunks,
    )
    assert answer.startswith("HTTP/1.1 413"), answer[:300]
    assert "1048576 bytes" in answer
    # the backlog route takes more (a full batch), and refuses past its own limit
    big = b"x" * MiB
    chunks = [b"%x\r\n%s\r\n" % (len(big), big)] * (MAX_BATCH_BYTES // MiB + 2)
    answer = _raw(
        live.port,
        _head(
            "POST",
            f"/api/v1/robots/{fleet.robot_id}/batch",
            {
                **fleet.auth("robot"),
                "Content-Type": "application/json",
                "Transfer-Encoding": "chunked",
            },
        ),
        chunks,
    )
    assert answer.startswith("HTTP/1.1 413") and str(MAX_BATCH_BYTES) in answer, answer[:300]


def test_bodies_within_the_limits_are_served(fleet: Fleet) -> None:
    rows = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {"row": i},
                "geometry": {
                    "type": "LineString",
                    "coordinates": [[0.0, i * 0.76], [400.0, i * 0.76]],
                },
            }
            for i in range(1000)
        ],
    }
    r = fleet.client.post(
        "/api/v1/fields",
        headers=fleet.auth("agronomist"),
        json={"name": "big", "crop": "corn", "row_spacing_m": 0.76, "rows_geojson": rows},
    )
    assert r.status_code == 201, r.text


# -- bounded strings and objects from robots ---------------------------------------------------


def _link(fleet: Fleet):  # type: ignore[no-untyped-def]
    return fleet.client.websocket_connect(
        f"/api/v1/robots/{fleet.robot_id}/link", headers=fleet.auth("robot")
    )


def _hello(ws) -> None:  # type: ignore[no-untyped-def]
    ws.send_json({"type": "hello", "protocol": PROTOCOL, "agent_version": "test"})
    assert ws.receive_json()["type"] == "welcome"


def _envelope(seq: int, body: dict[str, Any]) -> dict[str, Any]:
    return {"seq": seq, "time_utc": "2026-12-13T10:00:00Z", "body": body}


def _count(fleet: Fleet, table: str) -> int:
    with fleet.db.read() as conn:
        return int(conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])


def test_oversized_robot_strings_are_refused_and_nothing_is_stored(fleet: Fleet) -> None:
    huge_event = {"kind": "event", "name": "boot", "detail": {"log": "x" * (5 * MiB)}}
    huge_status = {"kind": "status", "mode": "idle", "agent_version": "v" * (2 * MiB)}
    with _link(fleet) as ws:
        _hello(ws)
        for body in (huge_event, huge_status):
            ws.send_json({"type": "batch", "messages": [_envelope(1, body)]})
            err = ws.receive_json()
            assert err["type"] == "error" and "nothing stored" in err["message"], err
            assert len(err["message"]) <= 2000
        assert str(MAX_OBJECT_BYTES) in json.dumps(err) or "200 characters" in err["message"]
        ws.send_json(
            {"type": "batch", "messages": [_envelope(1, {"kind": "status", "mode": "idle"})]}
        )
        assert ws.receive_json()["stored"] == 1  # the link stayed up
    assert _count(fleet, "events") == 0
    robots = fleet.client.get("/api/v1/robots", headers=fleet.auth("viewer"))
    assert len(robots.content) < 10_000


def test_a_hello_with_an_oversized_agent_version_is_refused(fleet: Fleet) -> None:
    with _link(fleet) as ws:
        ws.send_json({"type": "hello", "protocol": PROTOCOL, "agent_version": "v" * (2 * MiB)})
        err = ws.receive_json()
        assert err["type"] == "error" and "agent_version" in err["message"], err


# -- no NaN or infinity, in or out -------------------------------------------------------------


def test_non_finite_numbers_from_a_robot_are_refused(fleet: Fleet) -> None:
    c = fleet.client
    field = c.post(
        "/api/v1/fields",
        headers=fleet.auth("agronomist"),
        json={"name": "north", "crop": "corn", "row_spacing_m": 0.76},
    ).json()
    run = c.post(
        f"/api/v1/robots/{fleet.robot_id}/runs",
        headers=fleet.auth("agronomist"),
        json={"field_id": field["id"], "row": "1", "speed_mps": 0.5, "growth_stage": "late"},
    ).json()
    telemetry = '{"kind": "telemetry", "run_id": "%s", "distance_along_row_m": %s}'
    with _link(fleet) as ws:
        _hello(ws)
        ws.receive_json()  # the start_run command
        for number in ("1e999", "-1e999", "NaN", "Infinity"):
            ws.send_text(
                '{"type": "batch", "messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
                f'"body": {telemetry % (run["id"], number)}}}]}}'
            )
            err = ws.receive_json()
            assert err["type"] == "error" and "finite" in err["message"], (number, err)
        event = {"kind": "event", "name": "x", "detail": {"v": float("inf")}}
        ws.send_text(json.dumps({"type": "batch", "messages": [_envelope(1, event)]}))
        assert ws.receive_json()["type"] == "error"
        # a finite one still counts, and 1e308 twice does not sum to infinity: it is refused
        ws.send_text(
            '{"type": "batch", "messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
            f'"body": {telemetry % (run["id"], "1e308")}}}]}}'
        )
        assert ws.receive_json()["type"] == "error"
    r = c.post(
        f"/api/v1/robots/{fleet.robot_id}/batch",
        headers={**fleet.auth("robot"), "Content-Type": "application/json"},
        content='{"messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
        f'"body": {telemetry % (run["id"], "NaN")}}}]}}',
    )
    assert r.status_code == 422, r.text
    _strict(r.text)
    assert _count(fleet, "telemetry") == 0 and _count(fleet, "events") == 0
    for group_by in ("robot", "all", "run"):
        m = c.get(
            f"/api/v1/metrics/m-per-intervention?group_by={group_by}", headers=fleet.auth("viewer")
        )
        assert m.status_code == 200
        _strict(m.text)
    robot = c.get(f"/api/v1/robots/{fleet.robot_id}", headers=fleet.auth("viewer"))
    _strict(robot.text)


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_a_non_finite_number_in_a_persons_body_is_422(fleet: Fleet, number: str) -> None:
    c, headers = fleet.client, {**fleet.auth("agronomist"), "Content-Type": "application/json"}
    field = c.post(
        "/api/v1/fields",
        headers=headers,
        content=f'{{"name": "n", "crop": "corn", "row_spacing_m": {number}}}',
    )
    assert field.status_code == 422, field.text
    assert "row_spacing_m" in _strict(field.text)["detail"][0]["loc"]
    nested = c.post(
        "/api/v1/fields",
        headers=headers,
        content='{"name": "n", "crop": "corn", "row_spacing_m": 0.76, "rows_geojson": '
        f'{{"type": "LineString", "coordinates": [[0, {number}]]}}}}',
    )
    assert nested.status_code == 422, nested.text
    _strict(nested.text)
    run = c.post(
        f"/api/v1/robots/{fleet.robot_id}/runs",
        headers=headers,
        content=f'{{"field_id": 1, "row": "1", "speed_mps": {number}, "growth_stage": "late"}}',
    )
    assert run.status_code == 422, run.text
    _strict(run.text)
    name = c.post(
        "/api/v1/fields",
        headers=headers,
        content=f'{{"name": {number}, "crop": "corn", "row_spacing_m": 1}}',
    )
    assert name.status_code == 422, name.text  # a NaN where a string goes: echoed as a string
    _strict(name.text)
    assert _count(fleet, "fields") == 0


# -- bounded API bodies and safe versions ------------------------------------------------------


@pytest.mark.parametrize(
    "version", ["../../etc/passwd", "a/b", "v1\r\nX-Evil: 1", "..", ".hidden", "x" * 65]
)
def test_unsafe_versions_are_refused_wherever_the_server_takes_one(
    fleet: Fleet, version: str
) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    for method, path, body in (
        ("PUT", "/api/v1/aliases/stable", {"version": version}),
        ("POST", "/api/v1/rollouts", {"version": version, "stages": [[fleet.robot_id]]}),
        (
            "POST",
            f"/api/v1/robots/{fleet.robot_id}/commands",
            {"name": "deploy_model", "version": version},
        ),
    ):
        r = c.request(method, path, headers=admin, json=body)
        assert r.status_code == 422, (path, r.text)
        assert "is not allowed" in r.text, r.text
    r = c.post(
        "/api/v1/models",
        headers={**admin, "Content-Type": "application/octet-stream"},
        content=_signed_with_version(fleet, version),
    )
    assert r.status_code == 422 and "is not allowed" in r.text, r.text
    assert _count(fleet, "models") == 0
    if "/" not in version and version != "..":  # these do not reach the route (404)
        r = c.get(f"/api/v1/models/{quote(version, safe='')}", headers=fleet.auth("viewer"))
        assert r.status_code == 422, r.text


def _signed_with_version(fleet: Fleet, version: str) -> bytes:
    """A package from a trusted signer whose manifest names ``version`` (``pack`` itself
    refuses such a version, so the manifest is signed by hand)."""
    import io
    import zipfile

    from cropfollow.modelpack import MANIFEST, SIGNATURE, load_private_key

    good = package_bytes(fleet.signing_key, "placeholder")
    src = zipfile.ZipFile(io.BytesIO(good))
    manifest = json.loads(src.read(MANIFEST))
    manifest["version"] = version
    manifest_bytes = json.dumps(manifest, indent=2, sort_keys=True).encode()
    key = load_private_key(fleet.signing_key)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(MANIFEST, manifest_bytes)
        z.writestr(SIGNATURE, key.sign(manifest_bytes).hex())
        for name in src.namelist():
            if name not in (MANIFEST, SIGNATURE):
                z.writestr(name, src.read(name))
    return out.getvalue()


def test_api_lists_and_strings_are_bounded(fleet: Fleet) -> None:
    """Refused by the body's model (a 422 naming the field), before any lookup."""
    c, admin = fleet.client, fleet.auth("admin")
    for body, field in (
        ({"version": "1.0.0", "stages": [[fleet.robot_id]] * 101}, "stages"),
        ({"version": "1.0.0", "stages": [list(range(1, 10_002))]}, "stages"),
        ({"version": "1.0.0", "stages": [[2**63]]}, "stages"),
        ({"version": "1.0.0", "stages": [[1]], "max_failures": 2**63}, "max_failures"),
    ):
        r = c.post("/api/v1/rollouts", headers=admin, json=body)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][1] == field, r.text[:300]
    long_name = {"name": "n" * 201, "crop": "corn", "row_spacing_m": 0.76}
    r = c.post("/api/v1/fields", headers=fleet.auth("agronomist"), json=long_name)
    assert r.status_code == 422
