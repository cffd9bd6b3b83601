"""The robot's side of the fleet link: a durable outbox and a WebSocket client.

``Outbox`` is a SQLite file on the robot: ``put`` gives each message the next sequence
number (AUTOINCREMENT, so a number is never reused even after its row is deleted), and a
row is deleted only when the server has acknowledged it. A crash, a reboot or a day without
signal therefore loses nothing; the server drops what it already has.

``LinkClient.run`` keeps a link up: connect (with backoff), hello, welcome (the server says
the highest sequence it stored, which the outbox drops), then send batches from the outbox
with up to ``WINDOW`` unacknowledged, and hand each command down to ``on_command``, whose
acknowledgements go back through the outbox like any other message.

Camera previews (``robot_agent.preview``) share the link but never the outbox: a
``PreviewLease`` from the server goes to the ``PreviewFeed``; a preview it hands over is sent
only when the outbox has nothing unsent (so never ahead of a command's ack, status or
telemetry), one at a time until its ``PreviewAck``, and is dropped if it cannot go within
``PREVIEW_WAIT_S``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import secrets
import sqlite3
import ssl
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from pydantic import TypeAdapter

from cropfollow.messages import (
    MAX_BATCH,
    MAX_FRAME_BYTES,
    PROTOCOL,
    Ack,
    Batch,
    Body,
    Command,
    CommandAckBody,
    Envelope,
    EventBody,
    Hello,
    LinkError,
    Preview,
    PreviewAck,
    PreviewLease,
    Welcome,
    down_adapter,
)
from robot_agent.preview import PreviewFeed, PreviewJpeg

WINDOW = 4  # batches in flight before the sender waits for an ack
BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 5.0)  # reconnect delays; the last repeats
IDLE_POLL_S = 0.05  # an idle sender looks at the outbox this often without a notify()
# A preview not sent this long after it was handed over is dropped (the outbox kept the link
# busy): a person wants the frame of now, not of a while ago.
PREVIEW_WAIT_S = 0.5
# A preview unacknowledged this long no longer holds the next back (its ack was lost, or the
# server dropped it without one): a 96 KiB frame over a slow farm link takes about a second.
PREVIEW_ACK_TIMEOUT_S = 5.0


class Outbox:
    """The robot's durable queue of messages for the server.

    Its id (``outbox_id``, random, made with the file) tells the server which sequence the
    numbers belong to: a new file (a reflash, a new SD card) is a new sequence there, so its
    seq 1 is not taken for a duplicate of the old file's. A file made by an agent from
    before outbox ids keeps the robot's legacy sequence (``outbox_id`` None)."""

    def __init__(self, path: Path) -> None:
        self._conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._conn.execute("PRAGMA journal_mode = WAL")
        self._conn.execute("PRAGMA synchronous = NORMAL")
        self._conn.execute("BEGIN IMMEDIATE")
        upgraded = self._table_exists("outbox") and not self._table_exists("meta")
        self._conn.execute(
            "CREATE TABLE IF NOT EXISTS outbox (seq INTEGER PRIMARY KEY AUTOINCREMENT, "
            "time_utc TEXT NOT NULL, body TEXT NOT NULL)"
        )
        self._conn.execute(
            "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)"
        )
        # '' marks a file an older agent made: its numbers continue the legacy sequence
        self._conn.execute(
            "INSERT OR IGNORE INTO meta (key, value) VALUES ('outbox_id', ?)",
            ("" if upgraded else secrets.token_hex(16),),
        )
        value = self._conn.execute("SELECT value FROM meta WHERE key = 'outbox_id'").fetchone()[0]
        self._conn.execute("COMMIT")
        self.outbox_id: str | None = value or None
        self._lock = threading.Lock()
        self._body = TypeAdapter(Body)

    def _table_exists(self, name: str) -> bool:
        return (
            self._conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?", (name,)
            ).fetchone()
            is not None
        )

    def put(self, body: Body, time_utc: datetime | None = None) -> int:
        return self.put_many([body], time_utc)[-1]

    def put_many(self, bodies: list[Body], time_utc: datetime | None = None) -> list[int]:
        t = (time_utc or datetime.now(UTC)).isoformat()
        with self._lock:
            self._conn.execute("BEGIN")
            seqs = [
                int(
                    self._conn.execute(
                        "INSERT INTO outbox (time_utc, body) VALUES (?, ?)",
                        (t, b.model_dump_json()),
                    ).lastrowid
                    or 0
                )
                for b in bodies
            ]
            self._conn.execute("COMMIT")
        return seqs

    def pending(self, after_seq: int = 0, limit: int = MAX_BATCH) -> list[Envelope]:
        with self._lock:
            rows = self._conn.execute(
                "SELECT seq, time_utc, body FROM outbox WHERE seq > ? ORDER BY seq LIMIT ?",
                (after_seq, limit),
            ).fetchall()
        return [
            Envelope(
                seq=s,
                time_utc=datetime.fromisoformat(t),
                body=self._body.validate_python(json.loads(b)),
            )
            for s, t, b in rows
        ]

    def ack(self, up_to_seq: int) -> int:
        with self._lock:
            return self._conn.execute("DELETE FROM outbox WHERE seq <= ?", (up_to_seq,)).rowcount

    def number_after(self, seq: int) -> int:
        """Number new messages after ``seq`` (the server's stored sequence for this outbox,
        from its welcome); returns the highest number this file had given. A file restored
        from an older copy would otherwise number its new messages with numbers the server
        already stored, and they would be dropped as duplicates."""
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            # AUTOINCREMENT keeps its high-water mark in sqlite_sequence (sqlite.org/autoinc.html)
            cur = self._conn.execute("SELECT seq FROM sqlite_sequence WHERE name = 'outbox'")
            row = cur.fetchone()
            given = int(row[0]) if row is not None else 0
            if row is None:
                self._conn.execute(
                    "INSERT INTO sqlite_sequence (name, seq) VALUES ('outbox', ?)", (seq,)
                )
            elif row[0] < seq:
                self._conn.execute(
                    "UPDATE sqlite_sequence SET seq = ? WHERE name = 'outbox'", (seq,)
                )
            self._conn.execute("COMMIT")
        return given

    def depth(self) -> int:
        with self._lock:
            return int(self._conn.execute("SELECT COUNT(*) FROM outbox").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._conn.close()


CommandHandler = Callable[[Command], CommandAckBody | None]


class LinkClient:
    """Keeps one robot's link to the server up until ``stop`` is set."""

    def __init__(
        self,
        url: str,  # ws://host:port (the path is added)
        robot_id: int,
        key: str,
        outbox: Outbox,
        on_command: CommandHandler | None = None,
        batch_size: int = 200,
        agent_version: str = "",
        on_ack: Callable[[int], None] | None = None,
        tls: ssl.SSLContext | None = None,  # wss://: verifies the server (a pinned farm CA)
        preview: PreviewFeed | None = None,  # camera previews, while the server leases them
    ) -> None:
        if not 1 <= batch_size <= MAX_BATCH:
            raise ValueError(f"batch_size must lie in 1..{MAX_BATCH}, got {batch_size}")
        self.url = f"{url.rstrip('/')}/api/v1/robots/{robot_id}/link"
        self.key, self.outbox, self.on_command = key, outbox, on_command
        self.batch_size, self.agent_version = batch_size, agent_version
        self.on_ack = on_ack  # called with each ack's up_to_seq (benchmarks time storage)
        self.tls = tls
        self.acked_seq = 0
        self.connects = 0
        self.failures = 0  # sessions that failed or dropped: tests and status read it
        self.last_error = ""
        self.commands_seen: set[str] = set()  # a resent command is acknowledged, not redone
        self._wake: tuple[asyncio.AbstractEventLoop, asyncio.Event] | None = None
        self.preview = preview
        self.previews_sent = 0
        self.previews_dropped = 0  # handed over but not sent: the link was busy or down
        self.previews_acked = 0
        self._preview_lock = threading.Lock()
        self._preview_ready: tuple[PreviewJpeg, float] | None = None  # (preview, handed at)
        self._preview_in_flight: tuple[int, float] | None = None  # (seq, sent at)
        self._preview_seq = 0  # per link, from 1
        self._online = False
        if preview is not None:
            preview.attach(self.submit_preview, self.preview_busy)

    def notify(self) -> None:
        """Say the outbox has new messages (from any thread): the sender goes at once
        rather than at its next poll."""
        if self._wake is not None:
            loop, more = self._wake
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(more.set)

    def submit_preview(self, preview: PreviewJpeg) -> bool:
        """Take a preview to send (from any thread); False (dropped) if the link is down or a
        preview is already waiting or unacknowledged."""
        with self._preview_lock:
            if not self._online or self._preview_busy_locked():
                self.previews_dropped += 1
                return False
            self._preview_ready = (preview, time.monotonic())
        self.notify()
        return True

    def preview_busy(self) -> bool:
        """Whether a preview is waiting to go or unacknowledged."""
        with self._preview_lock:
            return self._preview_busy_locked()

    def _preview_busy_locked(self) -> bool:
        if self._preview_in_flight is not None:
            if time.monotonic() - self._preview_in_flight[1] < PREVIEW_ACK_TIMEOUT_S:
                return True
            self._preview_in_flight = None  # its ack was lost: the next may go
        return self._preview_ready is not None

    def _next_preview(self) -> Preview | None:
        """The waiting preview as a frame to send now (numbered, marked in flight); None if
        there is none or it waited too long (dropped)."""
        with self._preview_lock:
            ready, self._preview_ready = self._preview_ready, None
            if ready is None:
                return None
            jpeg, handed_s = ready
            if time.monotonic() - handed_s > PREVIEW_WAIT_S:
                self.previews_dropped += 1
                return None
            self._preview_seq += 1
            self._preview_in_flight = (self._preview_seq, time.monotonic())
            seq = self._preview_seq
        return Preview(
            seq=seq,
            time_utc=jpeg.time_utc,
            width=jpeg.width,
            height=jpeg.height,
            jpeg_b64=base64.b64encode(jpeg.jpeg).decode("ascii"),
        )

    def _preview_acked(self, seq: int) -> None:
        with self._preview_lock:
            if self._preview_in_flight is not None and self._preview_in_flight[0] == seq:
                self._preview_in_flight = None
                self.previews_acked += 1

    def _previews_online(self, online: bool) -> None:
        """A link came up (numbering starts again) or went down (nothing waits for it)."""
        with self._preview_lock:
            self._online = online
            if self._preview_ready is not None:
                self.previews_dropped += 1
            self._preview_ready, self._preview_in_flight, self._preview_seq = None, None, 0
        if not online and self.preview is not None:
            self.preview.end_lease()

    async def run(self, stop: asyncio.Event) -> None:
        attempt = 0
        while not stop.is_set():
            try:
                await self._session(stop)
                attempt = 0
            except (TimeoutError, OSError, ConnectionError) as exc:
                self.failures += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            except Exception as exc:  # websockets' ConnectionClosed, InvalidStatus, …
                self.failures += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                status = getattr(getattr(exc, "response", None), "status_code", None)
                if status in (401, 403):  # a refused handshake: retrying cannot help
                    raise PermissionError(
                        f"the server refused this robot's key at {self.url} (HTTP {status}); "
                        "check the key `cropfollow server add-robot` printed"
                    ) from exc
            if stop.is_set():
                return
            delay = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
            attempt += 1
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), delay)

    async def _session(self, stop: asyncio.Event) -> None:
        import websockets

        down = down_adapter()
        async with websockets.connect(
            self.url,
            additional_headers={"Authorization": f"Bearer {self.key}"},
            max_size=MAX_FRAME_BYTES,
            # wss:// without a context: websockets verifies against the system's CAs
            **({"ssl": self.tls} if self.tls is not None else {}),
        ) as ws:
            hello = Hello(
                protocol=PROTOCOL,
                agent_version=self.agent_version,
                outbox_id=self.outbox.outbox_id,
            )
            await ws.send(hello.model_dump_json(exclude_none=True))
            welcome = down.validate_json(await asyncio.wait_for(ws.recv(), 10.0))
            if isinstance(welcome, LinkError):
                raise ConnectionError(f"server refused the hello: {welcome.message}")
            assert isinstance(welcome, Welcome)
            given = self.outbox.number_after(welcome.stored_seq)
            if welcome.stored_seq > given:
                # The server holds numbers this file never gave: it is an older copy of this
                # outbox (restored from a backup). What it still held up to stored_seq is
                # acked as already stored; say so, in a message numbered past it.
                self.outbox.put(
                    EventBody(
                        level="warning",
                        name="outbox_restored",
                        detail={"stored_seq": welcome.stored_seq, "outbox_high_seq": given},
                    )
                )
            self.outbox.ack(welcome.stored_seq)
            self.connects += 1
            self.acked_seq = welcome.stored_seq
            if self.on_ack is not None and welcome.stored_seq:
                self.on_ack(welcome.stored_seq)  # stored before the link dropped
            sent_upto = self.acked_seq
            in_flight: list[int] = []
            credit = asyncio.Event()
            credit.set()
            more = asyncio.Event()
            more.set()
            self._wake = (asyncio.get_running_loop(), more)
            self._previews_online(True)

            async def sender() -> None:
                nonlocal sent_upto
                while not stop.is_set():
                    if len(in_flight) >= WINDOW:
                        credit.clear()
                        await credit.wait()
                        continue
                    batch = self.outbox.pending(sent_upto, self.batch_size)
                    if not batch:
                        # only now, with nothing of the outbox unsent: never ahead of an ack
                        preview = self._next_preview()
                        if preview is not None:
                            await ws.send(preview.model_dump_json())
                            self.previews_sent += 1
                            continue
                        more.clear()
                        with contextlib.suppress(asyncio.TimeoutError):
                            await asyncio.wait_for(more.wait(), IDLE_POLL_S)
                        continue
                    # the link's outbox is the hello's: the batch need not name it
                    await ws.send(Batch(messages=batch).model_dump_json(exclude={"outbox_id"}))
                    sent_upto = batch[-1].seq
                    in_flight.append(sent_upto)

            async def receiver() -> None:
                async for text in ws:
                    frame = down.validate_json(text)
                    if isinstance(frame, Ack):
                        self.outbox.ack(frame.up_to_seq)
                        self.acked_seq = max(self.acked_seq, frame.up_to_seq)
                        if self.on_ack is not None:
                            self.on_ack(frame.up_to_seq)
                        while in_flight and in_flight[0] <= frame.up_to_seq:
                            in_flight.pop(0)
                        credit.set()
                    elif isinstance(frame, Command):
                        self._handle(frame)
                        more.set()
                    elif isinstance(frame, PreviewLease):
                        if self.preview is not None:
                            self.preview.lease(frame.ttl_s, frame.max_hz)
                    elif isinstance(frame, PreviewAck):
                        self._preview_acked(frame.seq)
                    elif isinstance(frame, LinkError):
                        self.last_error = frame.message

            tasks = [
                asyncio.create_task(sender()),
                asyncio.create_task(receiver()),
                asyncio.create_task(stop.wait()),
            ]
            try:
                done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                self._previews_online(False)
            for t in pending:
                t.cancel()
            for t in done:
                if t.exception() is not None:
                    raise t.exception()  # type: ignore[misc]

    def _handle(self, cmd: Command) -> None:
        if cmd.id in self.commands_seen:
            self.outbox.put(
                CommandAckBody(command_id=cmd.id, state="received", detail="already have it")
            )
            return
        self.commands_seen.add(cmd.id)
        self.outbox.put(CommandAckBody(command_id=cmd.id, state="received"))
        if self.on_command is not None:
            ack = self.on_command(cmd)
            if ack is not None:
                self.outbox.put(ack)
