"""Child processes that end with the command that started them.

A benchmark or demo starts a server and robot-load processes. Killed by Ctrl-C it stops
them in its ``finally`` blocks; killed by SIGTERM (a timeout, a job runner) Python runs no
``finally`` at all, and killed by SIGKILL nothing runs. Either way the children kept
running, holding ports and CPU, and the next measurement on this machine ran beside them.
Two guards: the parent turns SIGTERM into KeyboardInterrupt (so its clean-up runs), and
each child asks Linux to send it SIGTERM when its parent dies (``PR_SET_PDEATHSIG``), which
also covers SIGKILL.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Iterator, Mapping

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
# Set by LocalServer in its child's environment: the pid the `cropfollow` command in that
# child must not outlive (read by ``cropfollow_tools.cli.main``).
PARENT_PID_ENV = "CROPFOLLOW_EXIT_WITH_PARENT"


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask the kernel to SIGTERM this process when its parent exits (Linux; elsewhere a no-op).

    ``parent_pid``: the parent that must still be alive; if it is already gone (it died
    before this call, so the kernel's signal will never come), this process exits now.
    Call it first thing in a child (a ``subprocess`` ``preexec_fn`` or a
    ``multiprocessing`` target).
    """
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        return  # not fatal: the parent's own clean-up still stops this child
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def die_with_parent_from_env(environ: Mapping[str, str]) -> None:
    """`die_with_parent` for the pid in PARENT_PID_ENV, when that variable is set."""
    value = environ.get(PARENT_PID_ENV)
    if not value:
        return
    try:
        pid = int(value)
    except ValueError:
        raise ValueError(f"{PARENT_PID_ENV}={value!r}: give a process id (an integer)") from None
    die_with_parent(pid)


def die_with_multiprocessing_parent() -> None:
    """`die_with_parent` for a ``multiprocessing`` child (its parent's pid is known to it)."""
    parent = multiprocessing.parent_process()
    die_with_parent(parent.pid if parent is not None else None)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within: SIGTERM raises KeyboardInterrupt in the main thread, so ``finally`` runs."""
    try:
        previous = signal.signal(signal.SIGTERM, _interrupt)
    except ValueError:  # not the main thread: signals cannot be handled here
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
