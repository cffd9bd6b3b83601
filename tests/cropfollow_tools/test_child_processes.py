"""Children started by a benchmark end with it, however it is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cropfollow_tools.child_processes import (
    PARENT_PID_ENV,
    die_with_parent_from_env,
    sigterm_as_interrupt,
)

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG")

# A parent that starts a child which sleeps with die_with_parent_from_env set, prints the
# child's pid, and waits to be killed.
PARENT = textwrap.dedent(
    f"""
    import os, subprocess, sys, time
    env = {{**os.environ, {PARENT_PID_ENV!r}: str(os.getpid())}}
    code = (
        "import os, time\\n"
        "from cropfollow_tools.child_processes import die_with_parent_from_env\\n"
        "die_with_parent_from_env(os.environ)\\n"
        "print('ready', flush=True)\\n"
        "time.sleep(60)\\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE)
    assert child.stdout.readline().strip() == b"ready"
    print(child.pid, flush=True)
    time.sleep(60)
    """
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead; reaped or not, it holds no port or CPU
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(") ")[1][0] != "Z"


def test_a_child_dies_when_its_parent_is_killed_with_sigkill() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE)
    try:
        child_pid = int(parent.stdout.readline())  # type: ignore[union-attr]
        assert _alive(child_pid)
        parent.send_signal(signal.SIGKILL)  # nothing of the parent's clean-up runs
        parent.wait(10)
        deadline = time.monotonic() + 10
        while _alive(child_pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child_pid), "the child outlived its SIGKILLed parent"
    finally:
        parent.kill()
        parent.wait(10)


def test_a_child_whose_parent_is_already_gone_exits_at_once() -> None:
    # pid 1 is never our parent here, so the guard sees the parent as gone
    probe = subprocess.run(
        [
            sys.executable,
            "-c",
            "import os\nfrom cropfollow_tools.child_processes import die_with_parent_from_env\n"
            "die_with_parent_from_env(os.environ)\nprint('survived')",
        ],
        env={**os.environ, PARENT_PID_ENV: "1"},
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert probe.returncode == 1 and "survived" not in probe.stdout


def test_a_malformed_parent_pid_is_refused_with_what_to_give() -> None:
    with pytest.raises(ValueError, match="give a process id"):
        die_with_parent_from_env({PARENT_PID_ENV: "abc"})
    die_with_parent_from_env({})  # unset: nothing happens


def test_sigterm_unwinds_like_ctrl_c_so_finally_runs() -> None:
    cleaned = []
    with pytest.raises(KeyboardInterrupt), sigterm_as_interrupt():
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here, at once
        finally:
            cleaned.append(True)
    assert cleaned == [True]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored afterwards
