"""Camera previews on the server: a watch leases previews from the robot's link (renewed,
lapsing to ttl 0), a preview is kept, acknowledged and served from an immutable URL (with the
bearer header or the watch's frame ticket, never the access token in the URL), an invalid one
is dropped with the link kept up, and a robot's real link client feeds a tablet's stream."""

from __future__ import annotations

import base64
import json
import threading
import time
from typing import Any

import anyio
import cv2
import httpx
import numpy as np
import pytest

from app.services.previews import FrameTickets, LinkLease, Previews, TicketRefusedError
from cropfollow.messages import PREVIEW_MAX_JPEG_BYTES, PROTOCOL
from tests.fleet import Fleet, LiveServer
from tests.waiting import until


def _jpeg(shade: int = 90, quality: int = 60) -> bytes:
    image = np.full((240, 320, 3), shade, np.uint8)
    image[:, ::40] = 30  # rows, so the picture is not flat
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return bytes(buf)


def _preview(seq: int, data: bytes) -> dict[str, Any]:
    return {
        "type": "preview",
        "seq": seq,
        "time_utc": "2026-12-16T10:00:00Z",
        "width": 320,
        "height": 240,
        "jpeg_b64": base64.b64encode(data).decode(),
    }


def _next(ws: Any, timeout_s: float = 5.0) -> dict[str, Any]:
    """The next frame the server sent, failing after ``timeout_s`` (the test client's own
    receive waits forever)."""

    async def get() -> Any:
        with anyio.fail_after(timeout_s):
            return await ws._send_rx.receive()

    message = ws.portal.call(get)
    assert message["type"] == "websocket.send", message
    return json.loads(message["text"])


def _link(fleet: Fleet) -> Any:
    ws = fleet.client.websocket_connect(
        f"/api/v1/robots/{fleet.robot_id}/link",
        headers={"Authorization": f"Bearer {fleet.robot_key}"},
    ).__enter__()
    ws.send_json({"type": "hello", "protocol": PROTOCOL, "agent_version": "test"})
    assert _next(ws)["type"] == "welcome"
    return ws


def _watch(fleet: Fleet, robot_id: int | None = None, role: str = "viewer") -> httpx.Response:
    rid = fleet.robot_id if robot_id is None else robot_id
    return fleet.client.post(f"/api/v1/robots/{rid}/camera/watch", headers=fleet.auth(role))


def _short_watches(fleet: Fleet, watch_s: float) -> Previews:
    state = fleet.client.app.state  # type: ignore[attr-defined]
    state.previews = Previews(state.links, watch_s=watch_s)
    return state.previews


def test_a_watch_leases_previews_renews_them_and_lets_them_lapse(fleet: Fleet) -> None:
    _short_watches(fleet, watch_s=0.8)
    r = _watch(fleet)
    assert r.status_code == 409 and "not connected" in r.json()["detail"]
    assert _watch(fleet, robot_id=999_999).status_code == 404
    assert _watch(fleet, role="robot").status_code == 403  # people watch; robots do not
    ws = _link(fleet)
    try:
        t0 = time.monotonic()
        answer = _watch(fleet).json()
        lease = _next(ws)
        assert lease["type"] == "preview_lease" and 0.5 < lease["ttl_s"] <= 0.8
        assert lease["max_hz"] == answer["max_hz"] == 1.0
        assert 0.5 < answer["expires_in_s"] <= 0.8 and answer["latest"] is None
        assert answer["ticket"].startswith("cfc_")
        time.sleep(0.4)
        _watch(fleet)  # a renewal before expiry moves the lease's end: sent again
        renewed = _next(ws)
        assert renewed["type"] == "preview_lease" and renewed["ttl_s"] > 0.5
        lapsed = _next(ws)  # nobody renews: ttl 0 once the watch has lapsed
        assert lapsed == {"type": "preview_lease", "ttl_s": 0.0, "max_hz": 1.0}
        assert time.monotonic() - t0 >= 1.1  # not before the renewed watch's end
    finally:
        ws.__exit__(None, None, None)


def test_a_link_lease_follows_the_watch_without_spinning() -> None:
    lease = LinkLease(max_hz=1.0, resend_min_s=1.0)
    assert lease.due(0.0, 10.0) is None and lease.wait_s(10.0) > 1.0  # never watched
    first = lease.due(25.0, 10.0)
    assert first is not None and first.ttl_s == 15.0
    assert lease.due(25.5, 11.0) is None  # a renewal that moves the end by 0.5 s: not sent
    assert lease.wait_s(11.0) == pytest.approx(5.0)  # an idle look; the end is 14 s away
    # the sent lease has run out but the watch goes on (by 0.5 s): sent again, not a spin
    again = lease.due(25.5, 25.0)
    assert again is not None and again.ttl_s == pytest.approx(0.5)
    assert lease.wait_s(25.0) == pytest.approx(0.5) and lease.holds(25.0)
    stop = lease.due(0.0, 25.6)  # nobody watches any more
    assert stop is not None and stop.ttl_s == 0.0 and lease.due(0.0, 26.0) is None
    assert lease.holds(27.4) and not lease.holds(27.6)  # 2 s of grace for one in flight


def test_a_frame_ticket_is_for_one_robot_many_loads_and_a_minute() -> None:
    now = [0.0]
    tickets = FrameTickets(clock=lambda: now[0])
    secret = "s" * 40
    ticket = tickets.issue(secret, user_id=7, token_hash="h", robot_id=3)
    assert ticket.startswith("cfc_") and ticket not in str(tickets._held)  # kept hashed
    for _ in range(3):  # an <img> per frame: the same ticket each time
        assert tickets.check(secret, ticket, 3).user_id == 7
    with pytest.raises(TicketRefusedError, match="robot 3's camera, not robot 4's"):
        tickets.check(secret, ticket, 4)
    with pytest.raises(TicketRefusedError, match="not recognised"):
        tickets.check(secret, ticket + "x", 3)
    now[0] = tickets.ttl_s + 0.1
    with pytest.raises(TicketRefusedError, match="expired"):
        tickets.check(secret, ticket, 3)
    tickets.issue(secret, 7, "h", 3)  # issuing drops the expired ones: memory stays bounded
    assert len(tickets._held) == 1


def test_a_preview_is_kept_acked_and_served_immutable_until_it_is_replaced(fleet: Fleet) -> None:
    previews = _short_watches(fleet, watch_s=10.0)
    ws = _link(fleet)
    try:
        ticket = _watch(fleet).json()["ticket"]
        assert _next(ws)["type"] == "preview_lease"
        frames = [_jpeg(shade=40 + 30 * i) for i in range(previews.kept + 1)]
        urls = []
        for i, data in enumerate(frames, start=1):
            ws.send_json(_preview(i, data))
            assert _next(ws) == {"type": "preview_ack", "seq": i}
            latest = previews.latest(fleet.robot_id)
            assert latest is not None and latest.jpeg == data
            urls.append(latest.url)
        first, last = urls[0], urls[-1]
        assert len(set(urls)) == len(urls)  # one URL per picture, never reused
        assert _watch(fleet).json()["latest"]["url"] == last
        got = fleet.client.get(last, headers=fleet.auth("viewer"))
        assert got.status_code == 200 and got.content == frames[-1]
        assert got.headers["content-type"] == "image/jpeg"
        assert got.headers["cache-control"] == "private, max-age=31536000, immutable"
        # an <img src> cannot send the header: the watch's frame ticket opens the frame
        by_ticket = fleet.client.get(f"{urls[-2]}?ticket={ticket}")
        assert by_ticket.status_code == 200 and by_ticket.content == frames[-2]
        # nothing else in the URL does: no credential, a token, another robot's ticket
        assert fleet.client.get(last).status_code == 401
        token = fleet.tokens["viewer"]
        assert fleet.client.get(f"{last}?ticket={token}").status_code == 401
        assert fleet.client.get(f"{last}?access_token={token}").status_code == 401
        other = f"/api/v1/robots/{fleet.other_robot_id}/camera/1.jpg?ticket={ticket}"
        refused = fleet.client.get(other)
        assert refused.status_code == 401 and "robot" in refused.json()["detail"]
        # the first was replaced past the kept few: gone, saying which is the latest
        gone = fleet.client.get(first, headers=fleet.auth("viewer"))
        assert gone.status_code == 404 and last in gone.json()["detail"]
        assert gone.headers["cache-control"] == "no-store"
        # a ticket ends with the sign-in it came from
        fleet.client.post("/api/v1/auth/logout", headers=fleet.auth("viewer"))
        ended = fleet.client.get(f"{last}?ticket={ticket}")
        assert ended.status_code == 401 and "ended" in ended.json()["detail"]
    finally:
        ws.__exit__(None, None, None)


def test_invalid_previews_are_dropped_and_the_link_stays_up(fleet: Fleet) -> None:
    previews = _short_watches(fleet, watch_s=10.0)
    ws = _link(fleet)
    try:
        ws.send_json(_preview(1, _jpeg()))  # nobody watches: no lease on this link
        assert _next(ws) == {"type": "preview_ack", "seq": 1}
        assert "no preview lease" in _next(ws)["message"]
        _watch(fleet)
        assert _next(ws)["type"] == "preview_lease"
        ws.send_json(_preview(2, b"\x89PNG\r\n\x1a\n" + bytes(200)))
        assert _next(ws) == {"type": "preview_ack", "seq": 2}
        assert "does not hold a JPEG" in _next(ws)["message"]
        ws.send_json({**_preview(3, _jpeg()), "jpeg_b64": "not base64!"})
        assert _next(ws) == {"type": "preview_ack", "seq": 3}
        assert "not valid base64" in _next(ws)["message"]
        huge = b"\xff\xd8\xff" + bytes(PREVIEW_MAX_JPEG_BYTES)
        ws.send_json(_preview(4, huge))  # over the wire type's bound: refused as a frame
        err = _next(ws)
        assert err["type"] == "error" and "jpeg_b64" in err["message"]
        assert previews.latest(fleet.robot_id) is None
        assert previews.dropped == {"no_lease": 1, "not_jpeg": 1, "bad_base64": 1}
        # the link still works: a batch is stored, a good preview kept
        ws.send_json(
            {
                "type": "batch",
                "messages": [
                    {
                        "seq": 1,
                        "time_utc": "2026-12-16T10:00:00Z",
                        "body": {"kind": "telemetry", "heading_deg": 1.0},
                    }
                ],
            }
        )
        assert _next(ws)["type"] == "ack"
        ws.send_json(_preview(5, _jpeg()))
        assert _next(ws) == {"type": "preview_ack", "seq": 5}
        assert previews.latest(fleet.robot_id) is not None and previews.accepted == 1
    finally:
        ws.__exit__(None, None, None)


def show_a_preview(ws: Any, api: str, fleet: Fleet) -> dict[str, Any]:
    """Over an open robot link (a ``websockets`` sync client, past its welcome) to a live
    server at ``api`` (…/api/v1): a viewer watches, the lease comes, one preview goes up and
    is acknowledged, so the stream's ``camera`` topic has one event; returns the watch's
    answer. For tests of every topic (tests/app/test_stream.py)."""
    watch = httpx.post(f"{api}/robots/{fleet.robot_id}/camera/watch", headers=fleet.auth("viewer"))
    assert watch.status_code == 200, watch.text
    lease = json.loads(ws.recv(timeout=10))
    assert lease["type"] == "preview_lease" and lease["ttl_s"] > 0, lease
    ws.send(json.dumps(_preview(1, _jpeg())))
    assert json.loads(ws.recv(timeout=10)) == {"type": "preview_ack", "seq": 1}
    return dict(watch.json())


def _camera_events(url: str, headers: dict, out: list, ready: threading.Event) -> None:
    with httpx.stream("GET", url, headers=headers, timeout=15) as r:
        event = None
        for line in r.iter_lines():
            if line.startswith(": connected"):
                ready.set()
            elif line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "camera":
                out.append(json.loads(line[6:]))


def test_a_robots_link_client_feeds_a_watching_tablet(fleet: Fleet, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """End to end over real sockets: the robot's LinkClient and PreviewFeed, the server
    process, and a tablet's watch, stream and <img>-style load with the frame ticket."""
    from robot_agent.link import LinkClient, Outbox
    from robot_agent.preview import PreviewFeed
    from tests.robot_agent.test_link import Running

    feed = PreviewFeed()
    image = np.zeros((480, 640, 3), np.uint8)
    image[:, 300:340] = (40, 160, 40)  # a green row down the middle
    with LiveServer(fleet.settings) as server:
        client = LinkClient(
            server.ws, fleet.robot_id, fleet.robot_key, Outbox(tmp_path / "o.db"), preview=feed
        )
        stop = threading.Event()

        def camera() -> None:  # the agent's loop: offers whenever the feed wants a frame
            while not stop.is_set():
                if feed.wanted(time.monotonic()):
                    feed.offer(image, time.monotonic())
                stop.wait(0.02)

        events: list[dict] = []
        ready = threading.Event()
        stream = threading.Thread(
            target=_camera_events,
            args=(
                f"{server.http}/api/v1/stream?topics=camera&max_events=2",
                fleet.auth("viewer"),
                events,
                ready,
            ),
            daemon=True,
        )
        stream.start()
        assert ready.wait(10)
        cam = threading.Thread(target=camera, daemon=True)
        cam.start()
        try:
            with Running(client):
                until(lambda: client.connects == 1)
                assert not feed.leased()  # nobody watches yet: no previews
                assert client.previews_sent == 0
                watch = httpx.post(
                    f"{server.http}/api/v1/robots/{fleet.robot_id}/camera/watch",
                    headers=fleet.auth("viewer"),
                ).json()
                until(lambda: len(events) >= 2, what="two camera events on the stream")
                frame = httpx.get(f"{server.http}{events[-1]['url']}?ticket={watch['ticket']}")
        finally:
            stop.set()
            cam.join(5)
    assert frame.status_code == 200 and "immutable" in frame.headers["cache-control"]
    picture = cv2.imdecode(np.frombuffer(frame.content, np.uint8), cv2.IMREAD_COLOR)
    assert picture.shape == (240, 320, 3)
    assert picture[120, 160, 1] > 120 > picture[120, 20, 1]  # the row, shrunk, in the middle
    assert events[-1]["robot_id"] == fleet.robot_id and events[-1]["width"] == 320
    assert events[1]["seq"] > events[0]["seq"]
    assert client.previews_acked >= 2 and feed.handed >= 2
