"""SQLite in WAL mode: one writer connection behind a lock, a fresh reader per request.

WAL lets readers run beside the single writer; ``synchronous=NORMAL`` keeps a commit to an
append to the WAL (durable across a process crash, which is what an at-least-once link
needs; an OS crash may lose the last commits, which robots resend because they were never
acknowledged — an ack is sent only after its commit).
"""

from __future__ import annotations

import os
import sqlite3
import threading
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import sqlite_utils

from migrations import migrations

BUSY_TIMEOUT_MS = 5000  # a reader waits this long for a checkpoint rather than failing
# The database holds password and key hashes, the model files are the fleet's: only the
# server's own user reads them. SQLite gives its -wal and -shm files the database's mode.
PRIVATE_FILE_MODE = 0o600
PRIVATE_DIR_MODE = 0o700


def now_utc() -> str:
    return iso_utc(datetime.now(UTC))


def iso_utc(t: datetime) -> str:
    """One text form for every stored time, so that text order is time order."""
    return t.astimezone(UTC).isoformat(timespec="milliseconds")


def private_file(path: Path) -> None:
    """Create ``path`` empty with mode 0600 if it is missing; tighten it if others may read it."""
    try:
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, PRIVATE_FILE_MODE))
    except FileExistsError:
        if path.stat().st_mode & 0o077:
            path.chmod(PRIVATE_FILE_MODE)


def write_private(path: Path, data: bytes) -> None:
    """Write ``path`` (created or replaced) readable by this user only."""
    fd = os.open(path, os.O_CREAT | os.O_TRUNC | os.O_WRONLY, PRIVATE_FILE_MODE)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, PRIVATE_FILE_MODE)  # a file that was there keeps its mode through O_TRUNC


def connect(path: Path) -> sqlite3.Connection:
    private_file(path)
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=5.0)
    conn.row_factory = sqlite3.Row
    conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
    conn.execute("PRAGMA journal_mode = WAL")
    conn.execute("PRAGMA synchronous = NORMAL")
    conn.execute("PRAGMA foreign_keys = ON")
    return conn


def pending_migrations(path: Path) -> list[str]:
    db = sqlite_utils.Database(connect(path))
    try:
        return [m.name for m in migrations().pending(db)]
    finally:
        db.conn.close()


def migrate(path: Path, stop_before: str | None = None) -> list[str]:
    """Apply pending migrations (each in its own transaction); return the names applied."""
    path.parent.mkdir(mode=PRIVATE_DIR_MODE, parents=True, exist_ok=True)
    for suffix in ("-wal", "-shm"):  # left by a server of an older version, perhaps 0644
        side = path.with_name(path.name + suffix)
        if side.exists() and side.stat().st_mode & 0o077:
            side.chmod(PRIVATE_FILE_MODE)
    conn = connect(path)
    db = sqlite_utils.Database(conn)
    try:
        before = pending_migrations(path)
        migrations().apply(db, stop_before=stop_before)
        after = set(pending_migrations(path))
        return [name for name in before if name not in after]
    finally:
        conn.close()


class WriterLock:
    """The writer connection's lock, with a fast lane: an urgent writer (an operator's
    command, an e-stop above all) takes it before every ordinary writer already waiting.

    A plain lock hands itself to whichever waiting thread the OS wakes first; with twenty
    robots' telemetry batches queued on it, an e-stop waited behind several of them
    (docs/app.md, "Measured"). Here the holder hands the lock to the next
    waiter directly — urgent ones first, then the ordinary ones in arrival order — waking
    that one thread only. Urgent writers are rare and short: ordinary ones cannot starve."""

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._held = False
        self._urgent: deque[threading.Lock] = deque()
        self._ordinary: deque[threading.Lock] = deque()

    def acquire(self, urgent: bool = False) -> None:
        with self._mutex:
            if not self._held:
                self._held = True
                return
            turn = threading.Lock()
            turn.acquire()
            (self._urgent if urgent else self._ordinary).append(turn)
        turn.acquire()  # released by the holder handing over: _held stayed True for us

    def release(self) -> None:
        with self._mutex:
            waiting = self._urgent or self._ordinary
            if waiting:
                waiting.popleft().release()
            else:
                self._held = False

    @contextmanager
    def hold(self, urgent: bool = False) -> Iterator[None]:
        self.acquire(urgent)
        try:
            yield
        finally:
            self.release()


class Database:
    """The server's database: ``write()`` for the one writer, ``read()`` for readers."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._writer = connect(path)
        self._lock = WriterLock()

    @contextmanager
    def write(self, urgent: bool = False) -> Iterator[sqlite3.Connection]:
        """One transaction on the writer connection; rolled back if the block raises.
        ``urgent``: ahead of the ordinary writers waiting (WriterLock)."""
        with self._lock.hold(urgent):
            self._writer.execute("BEGIN IMMEDIATE")
            try:
                yield self._writer
            except BaseException:
                self._writer.execute("ROLLBACK")
                raise
            self._writer.execute("COMMIT")

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        conn = connect(self.path)
        try:
            yield conn
        finally:
            conn.close()

    def close(self) -> None:
        with self._lock.hold():
            self._writer.close()


def iso_param(t: datetime | None) -> str | None:
    """A query's time bound in the stored form (a naive time is taken as UTC)."""
    if t is None:
        return None
    return iso_utc(t if t.tzinfo else t.replace(tzinfo=UTC))
