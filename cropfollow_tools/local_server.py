"""A fleet server process on this machine, for benchmarks and demos.

The robot side never imports the server (DESIGN.md's layering): it starts `cropfollow
server …` as a child process and talks to it over HTTP and WebSocket, as robots do.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def request_json(url: str, data: bytes | None = None, headers: dict[str, str] | None = None) -> Any:
    req = urllib.request.Request(url, data=data, headers=headers or {})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


class ServerProcess:
    """`cropfollow server run` as a child process on a loopback port, in dev mode."""

    def __init__(self, db: Path, port: int) -> None:
        self.db, self.port = db, port
        self.env = {**os.environ, "CROPFOLLOW_DEV_MODE": "1", "CROPFOLLOW_DB": str(db)}
        self.proc: subprocess.Popen[bytes] | None = None

    def cli(self, *args: str, env: dict[str, str] | None = None) -> str:
        return subprocess.run(
            [sys.executable, "-m", "cropfollow.cli", "server", *args],
            env={**self.env, **(env or {})},
            check=True,
            capture_output=True,
            text=True,
        ).stdout

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cropfollow.cli",
                "server",
                "run",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ],
            env=self.env,
        )
        deadline = time.monotonic() + 30
        while True:
            try:
                request_json(f"http://127.0.0.1:{self.port}/api/v1/health")
                return
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("the server did not start") from None
                time.sleep(0.05)

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)
