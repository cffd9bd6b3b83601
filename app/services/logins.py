"""Logins: password hashing behind its own small gate, and throttling of failed logins.

An anonymous client can send as many logins as it likes, and each wrong password costs an
argon2id hash (~0.3 s and 64 MiB here). So hashing never runs in the thread pool that
e-stops, batches and every other sync route share: it has its own ``slots`` threads, a
login waits at most ``wait_s`` for one and is then answered 429, and repeated failures lock
the (account, address) pair out before they cost a hash at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

from app.security import dummy_password_hash, verify_password

# Hash threads run at a lower CPU priority (Linux: a thread's nice value is its own), so on
# a small board the event loop and the e-stop path win the cores when both want them; CFS
# weighs nice 10 against nice 0 as 110 to 1024 (kernel/sched/core.c, sched_prio_to_weight).
HASH_THREAD_NICE = 10
GATE_RETRY_AFTER_S = 1  # a full gate drains in about one argon2 verify (~0.3 s here)
MAX_TRACKED = 10_000  # keys kept per table before expired ones are swept (memory bound)


class LoginRefusedError(Exception):
    """A login answered 429 before its password was checked; ``retry_after_s`` says when."""

    def __init__(self, message: str, retry_after_s: float) -> None:
        self.retry_after_s = max(1, math.ceil(retry_after_s))
        when = datetime.now(UTC) + timedelta(seconds=self.retry_after_s)
        super().__init__(
            f"{message}; try again in {self.retry_after_s} s "
            f"(after {when.isoformat(timespec='seconds')})"
        )


def _lower_priority() -> None:
    with contextlib.suppress(AttributeError, OSError):  # not Linux, or not permitted
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), HASH_THREAD_NICE)


class PasswordGate:
    """At most ``slots`` password hashes at once, on threads of their own.

    ``verify(stored_hash, password)`` may be replaced (tests make it slow or count calls).
    A user that does not exist is checked against a dummy hash made once per gate, so that a
    wrong password costs the same whether or not the user name is real.
    """

    def __init__(self, slots: int, wait_s: float) -> None:
        self.verify: Callable[[str, str], bool] = verify_password
        self.slots = slots
        self.wait_s = wait_s
        self._semaphore = asyncio.Semaphore(slots)  # binds to the server's loop on first wait
        self._pool = ThreadPoolExecutor(
            slots, thread_name_prefix="password-hash", initializer=_lower_priority
        )
        self._dummy: str | None = None
        self._dummy_lock = threading.Lock()
        self._busy = 0
        self._busy_lock = threading.Lock()

    @property
    def busy(self) -> int:
        """Hashes running now."""
        with self._busy_lock:
            return self._busy

    def dummy_hash(self) -> str:
        with self._dummy_lock:
            if self._dummy is None:
                self._dummy = dummy_password_hash()
            return self._dummy

    def _check(self, stored_hash: str | None, password: str) -> bool:
        with self._busy_lock:
            self._busy += 1
        try:
            ok = self.verify(stored_hash or self.dummy_hash(), password)
            return ok and stored_hash is not None
        finally:
            with self._busy_lock:
                self._busy -= 1

    async def check(self, stored_hash: str | None, password: str) -> bool:
        """Whether ``password`` matches (``None``: no such user, hashed all the same)."""
        if self._semaphore.locked():
            try:
                await asyncio.wait_for(self._semaphore.acquire(), self.wait_s)
            except TimeoutError:
                raise LoginRefusedError(
                    f"the server is checking {self.slots} other passwords", GATE_RETRY_AFTER_S
                ) from None
        else:
            await self._semaphore.acquire()
        loop = asyncio.get_running_loop()
        job = self._pool.submit(self._check, stored_hash, password)

        def release(_: object) -> None:  # when the hash ends, even if the client has gone
            with contextlib.suppress(RuntimeError):  # the loop closed at shutdown
                loop.call_soon_threadsafe(self._semaphore.release)

        job.add_done_callback(release)
        return await asyncio.wrap_future(job)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


@dataclass
class LoginThrottle:
    """Failed logins counted per (account, address), per address and per account.

    - ``max_failures`` failures in a row for one account from one address lock that pair out
      for ``lockout_s`` (GitLab's default: 10 failures, 10 minutes).
    - ``address_max_failures`` failures from one address within ``lockout_s``, whatever the
      accounts, lock the address out (guessing many user names).
    - ``account_max_failures`` failures for one account within ``lockout_s``, from all
      addresses, throttle the account, but not for addresses that have logged in to it
      before: so a client elsewhere cannot lock its real user out, and the limit lifts by
      itself once the window has passed.
    Kept in memory: a restart forgets it.
    """

    max_failures: int
    lockout_s: float
    account_max_failures: int
    address_max_failures: int
    clock: Callable[[], float] = time.monotonic
    _in_a_row: dict[tuple[str, str], int] = field(default_factory=dict)
    _locked_until: dict[tuple[str, str], float] = field(default_factory=dict)
    _by_address: dict[str, deque[float]] = field(default_factory=dict)
    _by_account: dict[str, deque[float]] = field(default_factory=dict)
    _known: set[tuple[str, str]] = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def check(self, account: str, address: str) -> None:
        """Raise LoginRefusedError if this login may not be tried now."""
        key = (account.lower(), address)
        now = self.clock()
        with self._lock:
            until = self._locked_until.get(key, 0.0)
            if until > now:
                raise LoginRefusedError(
                    f"{self.max_failures} failed logins in a row for this account from "
                    f"{address}: locked out for {self.lockout_s:.0f} s",
                    until - now,
                )
            recent = self._recent(self._by_address.get(address), now)
            if len(recent) >= self.address_max_failures:
                raise LoginRefusedError(
                    f"{len(recent)} failed logins from {address} within {self.lockout_s:.0f} s",
                    recent[0] + self.lockout_s - now,
                )
            recent = self._recent(self._by_account.get(key[0]), now)
            if len(recent) >= self.account_max_failures and key not in self._known:
                raise LoginRefusedError(
                    f"{len(recent)} failed logins for this account within "
                    f"{self.lockout_s:.0f} s; it can still be logged in to from addresses it "
                    "has been logged in to from before",
                    recent[0] + self.lockout_s - now,
                )

    def failed(self, account: str, address: str) -> bool:
        """Count a wrong password; True when this failure locks the pair out."""
        key = (account.lower(), address)
        now = self.clock()
        with self._lock:
            self._sweep(now)
            self._by_address.setdefault(address, deque()).append(now)
            self._by_account.setdefault(key[0], deque()).append(now)
            n = self._in_a_row.get(key, 0) + 1
            if n >= self.max_failures:
                self._in_a_row.pop(key, None)
                self._locked_until[key] = now + self.lockout_s
                return True
            self._in_a_row[key] = n
            return False

    def succeeded(self, account: str, address: str) -> None:
        key = (account.lower(), address)
        with self._lock:
            self._in_a_row.pop(key, None)
            if len(self._known) < MAX_TRACKED:
                self._known.add(key)

    def _recent(self, times: deque[float] | None, now: float) -> deque[float]:
        times = times if times is not None else deque()
        while times and times[0] <= now - self.lockout_s:
            times.popleft()
        return times

    def _sweep(self, now: float) -> None:
        """Drop what has expired once a table grows large (addresses and names are free)."""
        if len(self._locked_until) > MAX_TRACKED:
            self._locked_until = {k: t for k, t in self._locked_until.items() if t > now}
        for table in (self._by_address, self._by_account):
            if len(table) > MAX_TRACKED:
                for k in [k for k, v in table.items() if not self._recent(v, now)]:
                    del table[k]
        if len(self._in_a_row) > MAX_TRACKED:
            self._in_a_row.clear()  # counts of unfinished runs of failures: cheap to forget


@dataclass
class Logins:
    """What the login route needs, one per app (``app.state.logins``)."""

    gate: PasswordGate
    throttle: LoginThrottle

    def close(self) -> None:
        self.gate.close()
