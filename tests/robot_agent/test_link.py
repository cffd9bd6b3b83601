"""The robot's link client against a real server: the outbox drains, nothing is lost or
doubled across a server restart, and commands come down and are acknowledged."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import httpx

from cropfollow.messages import Command, CommandAckBody, TelemetryBody
from robot_agent.link import LinkClient, Outbox
from tests.fleet import Fleet, LiveServer
from tests.waiting import until


class Running:
    """A LinkClient on its own event loop in a thread."""

    def __init__(self, client: LinkClient) -> None:
        self.client = client
        self.loop = asyncio.new_event_loop()
        self.stop = asyncio.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self.client.run(self.stop))

    def __enter__(self) -> Running:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(10)


def _stored(fleet: Fleet) -> list[int]:
    with fleet.db.read() as conn:
        return [r[0] for r in conn.execute("SELECT seq FROM telemetry ORDER BY seq")]


def test_outbox_survives_a_server_restart_exactly_once(fleet: Fleet, tmp_path: Path) -> None:
    outbox = Outbox(tmp_path / "outbox.db")
    outbox.put_many([TelemetryBody(distance_along_row_m=i * 0.1) for i in range(300)])
    with LiveServer(fleet.settings) as server:
        port = server.port
        client = LinkClient(server.ws, fleet.robot_id, fleet.robot_key, outbox, batch_size=50)
        with Running(client):
            until(lambda: outbox.depth() == 0)
            assert _stored(fleet) == list(range(1, 301))
            server.__exit__(None, None, None)  # the server goes away mid-stream
            failed = client.failures
            outbox.put_many([TelemetryBody(distance_along_row_m=1.0) for _ in range(200)])
            # a connection attempt after the put has failed: nothing was dropped meanwhile
            until(lambda: client.failures > failed, what="a failed reconnect")
            assert outbox.depth() == 200  # kept on the robot until acknowledged
            with LiveServer(fleet.settings, port=port):
                until(lambda: outbox.depth() == 0)
        assert client.connects >= 2
    assert _stored(fleet) == list(range(1, 501))
    outbox.close()
    reopened = Outbox(tmp_path / "outbox.db")  # a reboot: sequence numbers are never reused
    assert reopened.put(TelemetryBody()) == 501


def test_commands_reach_the_handler_and_acks_reach_operators(fleet: Fleet, tmp_path: Path) -> None:
    seen: list[Command] = []

    def handle(cmd: Command) -> CommandAckBody:
        seen.append(cmd)
        return CommandAckBody(command_id=cmd.id, state="done", detail="paused")

    with LiveServer(fleet.settings) as server:
        outbox = Outbox(tmp_path / "outbox.db")
        client = LinkClient(server.ws, fleet.robot_id, fleet.robot_key, outbox, on_command=handle)
        with Running(client):
            until(lambda: client.connects == 1)
            t0 = time.monotonic()
            cmd = httpx.post(
                f"{server.http}/api/v1/robots/{fleet.robot_id}/estop",
                headers=fleet.auth("agronomist"),
            ).json()
            until(lambda: bool(seen))
            latency_s = time.monotonic() - t0
            url = f"{server.http}/api/v1/commands/{cmd['id']}"
            until(lambda: httpx.get(url, headers=fleet.auth("viewer")).json()["state"] == "done")
        assert seen[0].name == "estop" and latency_s < 5.0
        got = httpx.get(url, headers=fleet.auth("viewer")).json()
        assert got["detail"] == "paused"


def test_a_wrong_key_stops_the_client_with_a_clear_error(fleet: Fleet, tmp_path: Path) -> None:
    with LiveServer(fleet.settings) as server:
        client = LinkClient(server.ws, fleet.robot_id, "cfr_1_wrong", Outbox(tmp_path / "o.db"))

        async def go() -> str:
            try:
                await client.run(asyncio.Event())
            except PermissionError as exc:
                return str(exc)
            return "no error"

        assert "refused this robot's key" in asyncio.run(asyncio.wait_for(go(), 10))


def test_an_outbox_has_an_id_and_an_older_agents_file_keeps_the_legacy_one(
    tmp_path: Path,
) -> None:
    import sqlite3

    first = Outbox(tmp_path / "a.db")
    assert first.outbox_id is not None and len(first.outbox_id) == 32
    again_id = first.outbox_id
    first.close()
    assert Outbox(tmp_path / "a.db").outbox_id == again_id  # kept with the file
    assert Outbox(tmp_path / "b.db").outbox_id not in (None, again_id)  # a new file, a new id
    with sqlite3.connect(tmp_path / "old.db") as conn:  # as an agent before outbox ids made it
        conn.execute(
            "CREATE TABLE outbox (seq INTEGER PRIMARY KEY AUTOINCREMENT, "
            "time_utc TEXT NOT NULL, body TEXT NOT NULL)"
        )
    old = Outbox(tmp_path / "old.db")
    assert old.outbox_id is None  # its numbers continue the server's legacy sequence
    assert old.number_after(41) == 0 and old.put(TelemetryBody()) == 42
