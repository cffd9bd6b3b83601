"""The robot's camera preview: the JPEG it makes, the feed's lease and rate, and the link
client against a scripted server: at most one preview unacknowledged, none without a lease,
at most max_hz, never ahead of what the outbox holds (an e-stop's ack, telemetry), and never
in the outbox's database."""

from __future__ import annotations

import asyncio
import contextlib
import json
import sqlite3
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from cropfollow.messages import (
    PREVIEW_MAX_JPEG_BYTES,
    Ack,
    Command,
    CommandAckBody,
    PreviewAck,
    PreviewLease,
    StartRunArgs,
    TelemetryBody,
    Welcome,
)
from robot_agent.link import LinkClient, Outbox
from robot_agent.preview import (
    PREVIEW_HEIGHT,
    PREVIEW_WIDTH,
    PreviewFeed,
    PreviewJpeg,
    encode_preview,
)
from tests.robot_agent.test_link import Running
from tests.waiting import until

NOW = datetime(2026, 12, 16, 10, 0, tzinfo=UTC)


def _field(h: int = 480, w: int = 640) -> np.ndarray:
    image = np.full((h, w, 3), (60, 110, 90), np.uint8)
    image[:, w // 2 - 20 : w // 2 + 20] = (30, 170, 40)  # a row
    return image


def test_a_preview_is_a_small_jpeg_of_the_frame() -> None:
    jpeg = encode_preview(_field())
    assert jpeg is not None and jpeg[:3] == b"\xff\xd8\xff"
    picture = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert picture.shape == (PREVIEW_HEIGHT, PREVIEW_WIDTH, 3)
    assert picture[120, 160, 1] > 150 and picture[120, 20, 1] < 130  # the row stays in the middle
    noisy = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    at_60 = encode_preview(noisy)
    assert at_60 is not None and len(at_60) <= PREVIEW_MAX_JPEG_BYTES
    assert len(encode_preview(noisy, quality=95) or b"") > len(at_60)
    with pytest.raises(ValueError, match="uint8"):
        encode_preview(_field().astype(np.float32))
    with pytest.raises(ValueError, match="shape"):
        encode_preview(np.zeros((0, 0, 3), np.uint8))


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_the_feed_wants_frames_only_under_a_lease_at_its_rate_and_one_at_a_time() -> None:
    clock = FakeClock()
    feed = PreviewFeed(clock=clock)
    taken: list[Any] = []
    busy = [False]
    assert not feed.wanted(0.0)  # no link yet
    feed.attach(lambda p: taken.append(p) or True, lambda: busy[0])
    assert not feed.wanted(0.0) and not feed.offer(_field(), 0.0)  # no lease: nothing
    feed.lease(ttl_s=3.0, max_hz=2.0)
    assert feed.wanted(0.0) and feed.offer(_field(), 0.0)
    assert taken[0].width == 320 and taken[0].height == 240 and taken[0].jpeg[:2] == b"\xff\xd8"
    assert taken[0].time_utc.tzinfo is not None
    clock.t += 0.3
    assert not feed.offer(_field(), 0.3)  # 2 Hz: not due for 0.5 s
    clock.t += 0.2
    busy[0] = True  # the last one is unacknowledged
    assert not feed.wanted(0.5) and not feed.offer(_field(), 0.5)
    busy[0] = False
    assert feed.offer(_field(), 0.5)
    feed.lease(ttl_s=3.0, max_hz=50.0)  # more than the wire allows: capped at PREVIEW_MAX_HZ
    clock.t += 0.25
    assert not feed.wanted(0.75)
    clock.t += 0.25
    assert feed.wanted(1.0)
    clock.t += 3.1  # the lease ran out by itself
    assert not feed.wanted(4.1) and not feed.leased()
    feed.lease(ttl_s=5.0, max_hz=1.0)
    assert feed.wanted(4.1)
    feed.lease(ttl_s=0.0, max_hz=1.0)  # the server says stop
    assert not feed.wanted(4.1)
    feed.lease(ttl_s=5.0, max_hz=1.0)
    feed.end_lease()  # the link dropped
    assert not feed.wanted(4.1)
    assert len(taken) == feed.handed == 2 and feed.refused == 0
    with pytest.raises(ValueError, match="ttl_s"):
        feed.lease(ttl_s=-1.0, max_hz=1.0)


Script = Callable[["Session"], Awaitable[None]]


@dataclass
class Session:
    """One robot connection to the scripted server: what came up, when, and a way down."""

    ws: Any
    frames: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    new: asyncio.Event = field(default_factory=asyncio.Event)
    preview_ack_delay_s: float = 0.0
    acks_sent: list[tuple[float, int]] = field(default_factory=list)  # (when, preview seq)

    async def send(self, frame: Any) -> None:
        await self.ws.send(frame.model_dump_json())

    def previews(self) -> list[tuple[float, dict[str, Any]]]:
        return [(t, f) for t, f in self.frames if f["type"] == "preview"]

    async def wait_for(self, check: Callable[[], bool], timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not check():
            assert time.monotonic() < deadline, "the robot never sent what the script awaited"
            self.new.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.new.wait(), 0.1)


class ScriptedServer:
    """A WebSocket server on loopback, in a thread: welcomes the robot, acknowledges every
    batch at once and each preview after ``preview_ack_delay_s``, records every frame that
    comes up, and runs ``script`` alongside."""

    def __init__(self, script: Script, preview_ack_delay_s: float = 0.0) -> None:
        self.script, self.delay_s = script, preview_ack_delay_s
        self.sessions: list[Session] = []
        self.done = threading.Event()
        self.errors: list[BaseException] = []
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.port = 0

    async def _handle(self, ws: Any) -> None:
        session = Session(ws, preview_ack_delay_s=self.delay_s)
        self.sessions.append(session)
        json.loads(await ws.recv())  # the hello
        await session.send(Welcome(robot_id=1, stored_seq=0))
        later: set[asyncio.Task[None]] = set()

        async def ack_later(seq: int) -> None:
            await asyncio.sleep(session.preview_ack_delay_s)
            session.acks_sent.append((time.monotonic(), seq))
            await session.send(PreviewAck(seq=seq))

        async def receive() -> None:
            async for text in ws:
                frame = json.loads(text)
                session.frames.append((time.monotonic(), frame))
                session.new.set()
                if frame["type"] == "batch":
                    top = frame["messages"][-1]["seq"]
                    n = len(frame["messages"])
                    await session.send(Ack(up_to_seq=top, stored=n, duplicates=0))
                elif frame["type"] == "preview":
                    task = asyncio.create_task(ack_later(frame["seq"]))
                    later.add(task)
                    task.add_done_callback(later.discard)

        receiver = asyncio.create_task(receive())
        if len(self.sessions) > 1:  # a reconnect after the script: only welcome and acks
            await receiver
            return
        try:
            await self.script(session)
        except BaseException as exc:  # reported to the test's thread
            self.errors.append(exc)
        finally:
            self.done.set()
            for task in (*later, receiver):
                task.cancel()
            await asyncio.gather(*later, receiver, return_exceptions=True)

    def _run(self) -> None:
        import websockets

        async def main() -> None:
            self._stop = asyncio.Event()
            async with websockets.serve(self._handle, "127.0.0.1", 0, max_size=2**24) as srv:
                self.port = srv.sockets[0].getsockname()[1]
                self._ready.set()
                await self._stop.wait()

        self._loop.run_until_complete(main())
        self._loop.close()

    def __enter__(self) -> ScriptedServer:
        self._thread.start()
        assert self._ready.wait(10)
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)

    def result(self) -> Session:
        assert self.done.wait(20), "the script did not finish"
        if self.errors:
            raise self.errors[0]
        return self.sessions[0]


class Camera:
    """The agent's loop: offers a frame whenever the feed wants one."""

    def __init__(self, feed: PreviewFeed) -> None:
        self.feed, self.stop = feed, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.image = _field()

    def _run(self) -> None:
        while not self.stop.is_set():
            now = time.monotonic()
            if self.feed.wanted(now):
                self.feed.offer(self.image, now)
            self.stop.wait(0.01)

    def __enter__(self) -> Camera:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)


def _kinds(frame: dict[str, Any]) -> str:
    """A frame as the order test reads it: a batch says whether it holds the 9.0 m sample."""
    if frame["type"] != "batch":
        return str(frame["type"])
    held = [m["body"].get("distance_along_row_m") for m in frame["messages"]]
    return "batch 9.0" if 9.0 in held else "batch"


def _robot(tmp_path: Path, port: int, on_command: Any = None) -> tuple[LinkClient, PreviewFeed]:
    feed = PreviewFeed()
    outbox = Outbox(tmp_path / "outbox.db")
    client = LinkClient(f"ws://127.0.0.1:{port}", 1, "cfr_1_test", outbox, on_command, preview=feed)
    return client, feed


def test_previews_need_a_lease_keep_its_rate_and_wait_for_their_ack(tmp_path: Path) -> None:
    async def script(s: Session) -> None:
        await asyncio.sleep(0.6)  # a connected robot that nobody watches sends nothing
        assert not s.previews()
        await s.send(PreviewLease(ttl_s=1.6, max_hz=2.0))  # acks at once: the rate binds
        await s.wait_for(lambda: len(s.previews()) >= 3)
        s.preview_ack_delay_s = 0.9  # acks late: one at a time binds
        await asyncio.sleep(1.2)
        await s.send(PreviewLease(ttl_s=3.0, max_hz=2.0))
        lease_ends.append(time.monotonic() + 3.0)
        await asyncio.sleep(3.5)  # the lease runs out by itself; then nothing more comes

    lease_ends: list[float] = []

    with ScriptedServer(script) as server:
        client, feed = _robot(tmp_path, server.port)
        with Running(client), Camera(feed):
            session = server.result()
    times = [t for t, _ in session.previews()]
    seqs = [f["seq"] for _, f in session.previews()]
    assert seqs == list(range(1, len(seqs) + 1)) and len(seqs) >= 5
    gaps = np.diff(times)
    assert gaps.min() >= 0.5 - 0.05, gaps  # at most max_hz (2 Hz), less the socket's jitter
    acked = dict((seq, t) for t, seq in session.acks_sent)
    for (_sent, frame), nxt in zip(session.previews(), times[1:], strict=False):
        assert nxt >= acked[frame["seq"]], "a preview went while the last was unacknowledged"
    late = [g for t, g in zip(times[1:], gaps, strict=True) if t > times[0] + 2.0]
    assert late and min(late) >= 0.9 - 0.05  # the late acks set the pace
    assert times[-1] < lease_ends[0]  # nothing after the lease ended by itself
    assert times[-1] > lease_ends[0] - 3.0 + 0.9  # and previews went on under the renewed lease
    assert client.previews_sent == len(seqs) and feed.handed >= len(seqs)


def test_an_estop_ack_and_telemetry_never_wait_behind_a_preview(tmp_path: Path) -> None:
    ordered: list[str] = []

    async def script(s: Session) -> None:
        await s.send(PreviewLease(ttl_s=10.0, max_hz=2.0))
        await s.wait_for(lambda: len(s.previews()) >= 1)
        ready = threading.Event()

        def both_at_once() -> None:
            # a preview is waiting and the outbox gains a message, in one step of the link's
            # loop: the message must go first
            client.outbox.put(TelemetryBody(distance_along_row_m=9.0))
            jpeg = encode_preview(_field()) or b""
            assert client.submit_preview(PreviewJpeg(jpeg, 320, 240, datetime.now(UTC)))
            ready.set()

        await s.wait_for(lambda: not client.preview_busy())
        mark = len(s.frames)
        link_loop.call_soon_threadsafe(both_at_once)
        await s.wait_for(ready.is_set)
        await s.wait_for(lambda: any(f["type"] == "preview" for _, f in s.frames[mark:]))
        ordered.extend(_kinds(f) for _, f in s.frames[mark:])
        # an e-stop while previews flow: its ack is the next batch, within a preview at most
        sent = time.monotonic()
        await s.send(Command(id="e1", name="estop", issued_utc=datetime.now(UTC)))
        mark = len(s.frames)

        def acked() -> bool:
            return any(
                f["type"] == "batch"
                and any(m["body"].get("command_id") == "e1" for m in f["messages"])
                for _, f in s.frames[mark:]
            )

        await s.wait_for(acked)
        up = [(t, f) for t, f in s.frames[mark:]]
        first_ack = next(i for i, (_, f) in enumerate(up) if f["type"] == "batch")
        assert sum(f["type"] == "preview" for _, f in up[:first_ack]) <= 1
        assert up[first_ack][0] - sent < 1.0
        await asyncio.sleep(1.2)  # previews go on after it

    def handle(cmd: Command) -> CommandAckBody:
        return CommandAckBody(command_id=cmd.id, state="done", detail="stopped")

    with ScriptedServer(script) as server:
        client, feed = _robot(tmp_path, server.port, handle)
        running = Running(client)
        link_loop = running.loop
        telemetry_stop = threading.Event()

        def telemetry() -> None:  # the agent's 10 Hz telemetry, all along
            while not telemetry_stop.is_set():
                client.outbox.put(TelemetryBody(distance_along_row_m=1.0))
                client.notify()
                telemetry_stop.wait(0.1)

        feeder = threading.Thread(target=telemetry, daemon=True)
        with running, Camera(feed):
            feeder.start()
            session = server.result()
            telemetry_stop.set()
            feeder.join(5)
            until(lambda: client.outbox.depth() == 0, what="the outbox to drain")
    # the message put with the waiting preview went first
    assert ordered.index("batch 9.0") < ordered.index("preview"), ordered
    assert len(session.previews()) >= 3 and client.previews_sent >= 3
    # previews never entered the outbox: every number it gave is an envelope the server got
    envelopes = [  # the link may have come up again after the script: count every session's
        m
        for s in server.sessions
        for _, f in s.frames
        if f["type"] == "batch"
        for m in f["messages"]
    ]
    assert {m["body"]["kind"] for m in envelopes} <= {"telemetry", "command_ack"}
    with sqlite3.connect(tmp_path / "outbox.db") as db:
        given = db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'outbox'").fetchone()[0]
        columns = [r[1] for r in db.execute("PRAGMA table_info(outbox)")]
    assert given == len({m["seq"] for m in envelopes}) and columns == ["seq", "time_utc", "body"]


class _Shades:
    """A camera whose frame k is a flat grey of shade 8k (so a preview names its frame),
    30 frames a second; counts what it gave."""

    def __init__(self, clock: Any) -> None:
        self.clock, self.given, self._next_s = clock, 0, 0.0

    def read(self) -> Any:
        from robot_agent.hardware import CameraFrame

        now = self.clock.now()
        if now < self._next_s:
            return None
        self._next_s = now + 1 / 30
        self.given += 1
        shade = (8 * self.given) % 256
        return CameraFrame(np.full((240, 320, 3), shade, np.uint8), now, self.given)


def test_a_real_time_run_offers_the_frames_the_agent_reads_driving_and_held(
    tmp_path: Path,
) -> None:
    from robot_agent.agent import AgentConfig, Hardware
    from robot_agent.fleet import FleetReporter
    from robot_agent.hardware import ImuSample, MonotonicClock, OdometrySample
    from robot_agent.robot import drive_realtime

    clock = MonotonicClock()
    camera = _Shades(clock)

    class Still:
        def read_imu(self) -> ImuSample:
            return ImuSample(clock.now(), 0.0)

        def read_odometry(self) -> OdometrySample:
            return OdometrySample(clock.now(), 0.0, 0.0)

        def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
            pass

        def stop(self) -> None:
            pass

    class Port:
        def __init__(self, fn: Any) -> None:
            self.read = fn

    still = Still()
    hw = Hardware(camera, Port(still.read_imu), Port(still.read_odometry), still, clock)  # type: ignore[arg-type]
    reporter = FleetReporter(Outbox(tmp_path / "o.db"), "m1", "test")
    feed = PreviewFeed()
    sent: list[tuple[float, PreviewJpeg]] = []
    feed.attach(lambda p: sent.append((time.monotonic(), p)) or True, lambda: False)
    feed.lease(ttl_s=30.0, max_hz=2.0)
    reporter.preview = feed
    args = StartRunArgs(run_id="r1", field_id=1, row="1", speed_mps=0.5, growth_stage="late")
    reporter.handle(Command(id="c1", name="start_run", args=args.model_dump(), issued_utc=NOW))
    assert reporter.take_run() is not None
    stop = threading.Event()
    runs: list[Any] = []
    worker = threading.Thread(
        target=lambda: runs.append(
            drive_realtime(
                hw, lambda frame: None, AgentConfig(use_imu=False), fleet=reporter, stop=stop
            )
        ),
        daemon=True,
    )
    worker.start()
    until(lambda: len(sent) >= 2, what="previews while driving")
    reporter.handle(Command(id="c2", name="pause", issued_utc=NOW))
    paused_at = time.monotonic()
    until(lambda: reporter.mode == "paused", what="the pause")
    until(lambda: len([t for t, _ in sent if t > paused_at + 0.2]) >= 2, what="held previews")
    stop.set()
    worker.join(10)
    (run,) = runs
    assert run.outcome.end_reason == "stopped"
    times = [t for t, _ in sent]
    assert np.diff(times).min() >= 0.5 - 0.05  # 2 Hz, driving or held
    # each preview is one of the camera's frames, read once: by the agent, not again
    assert run.agent.frames_perceived == camera.given > 30
    shades = {(8 * k) % 256 for k in range(1, camera.given + 1)}
    for _, p in sent:
        picture = cv2.imdecode(np.frombuffer(p.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert picture.shape == (240, 320, 3)
        assert min(abs(int(picture.mean()) - s) for s in shades) <= 2
    assert len({p.jpeg for _, p in sent}) == len(sent)  # fresh frames, not one kept picture


def test_an_idle_robot_reads_its_camera_only_for_a_wanted_preview(tmp_path: Path) -> None:
    from robot_agent.fleet import FleetReporter
    from robot_agent.hardware import MonotonicClock
    from robot_agent.robot import RunOutcome, idle_previews, serve_runs

    clock = MonotonicClock()
    camera = _Shades(clock)
    reporter = FleetReporter(Outbox(tmp_path / "o.db"), "m1", "test")
    feed = PreviewFeed()
    sent: list[PreviewJpeg] = []
    feed.attach(lambda p: sent.append(p) or True, lambda: False)
    reporter.preview = feed
    stop = threading.Event()

    def no_runs(order: Any) -> RunOutcome:
        raise AssertionError("no run was ordered")

    worker = threading.Thread(
        target=serve_runs,
        args=(reporter, no_runs, stop, None, lambda m: None),
        kwargs={"while_idle": idle_previews(reporter, camera, clock)},
        daemon=True,
    )
    worker.start()
    time.sleep(0.5)
    assert camera.given == 0 and not sent  # nobody watches: the camera is not even read
    feed.lease(ttl_s=30.0, max_hz=2.0)
    until(lambda: len(sent) >= 3, what="idle previews")
    stop.set()
    worker.join(5)
    assert camera.given == len(sent)  # one read per preview, at 2 Hz, not the camera's 30
