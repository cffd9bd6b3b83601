"""A fleet server process on this machine, for benchmarks, demos and tests.

`cropfollow server run` as a child process on a loopback port: a real process, so the
ingest benchmark and the link tests can kill it as a power cut would, and the robot side
talks to it over HTTP and WebSocket as robots do. The one way this project stands up a live
server (tests/fleet.py configures it from a test's ``Settings``).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import ssl
import subprocess
import sys
import time
import urllib.request
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

from app.config import Settings
from cropfollow_tools.child_processes import PARENT_PID_ENV

START_TIMEOUT_S = 30.0  # a cold start imports FastAPI and migrates; ~2 s on a loaded 2-core box
STOP_TIMEOUT_S = 10.0


class ServerProcess(Protocol):
    """What LocalServer needs of its child: subprocess.Popen's process control."""

    def poll(self) -> int | None: ...
    def send_signal(self, sig: int) -> None: ...
    def terminate(self) -> None: ...
    def wait(self, timeout: float | None = None) -> int: ...


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def request_json(
    url: str,
    data: bytes | None = None,
    headers: dict[str, str] | None = None,
    tls_ca: Path | None = None,  # https://: the CA to verify the server against
) -> Any:
    req = urllib.request.Request(url, data=data, headers=headers or {})
    context = ssl.create_default_context(cafile=tls_ca) if url.startswith("https") else None
    with urllib.request.urlopen(req, timeout=30, context=context) as r:
        return json.loads(r.read())


def settings_env(settings: Settings) -> dict[str, str]:
    """``settings`` as the CROPFOLLOW_* variables that make the server read the same ones."""
    env = {}
    for name, value in settings.model_dump(mode="json").items():
        if value is None:
            continue
        text = json.dumps(value) if isinstance(value, list | dict | bool) else str(value)
        env[f"CROPFOLLOW_{name.upper()}"] = text
    return env


class LocalServer:
    """`cropfollow server run` on 127.0.0.1:PORT (a free one by default), on database ``db``.

    ``env`` adds or overrides CROPFOLLOW_* settings; without a secret in it, dev mode is on.
    It keeps its port across ``kill``/``stop`` and ``start``, so clients reconnect to it.
    """

    def __init__(
        self,
        db: Path,
        port: int = 0,
        env: Mapping[str, str] | None = None,
        tls: tuple[Path, Path] | None = None,  # (certificate, key): serve https:// and wss://
        tls_ca: Path | None = None,  # the CA that signed it, to check health over https
    ) -> None:
        self.db = db
        self.tls, self.tls_ca = tls, tls_ca
        self.port = port or free_port()
        extra = dict(env or {})
        dev = {} if "CROPFOLLOW_SECRET" in extra else {"CROPFOLLOW_DEV_MODE": "1"}
        self.env = {**os.environ, **dev, "CROPFOLLOW_DB": str(db), **extra}
        self.proc: ServerProcess | None = None

    @property
    def http(self) -> str:
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"{'wss' if self.tls else 'ws'}://127.0.0.1:{self.port}"

    def cli(self, *args: str, env: dict[str, str] | None = None) -> str:
        """`cropfollow server ARGS…` on this server's database; its standard output."""
        return subprocess.run(
            [sys.executable, "-m", "cropfollow_tools.cli", "server", *args],
            env={**self.env, **(env or {})},
            check=True,
            capture_output=True,
            text=True,
        ).stdout

    def _spawn(self, args: list[str]) -> ServerProcess:
        """`cropfollow ARGS…` as a child process with this server's environment."""
        # it ends when this process does, however this one dies (child_processes.py)
        env = {**self.env, PARENT_PID_ENV: str(os.getpid())}
        return subprocess.Popen([sys.executable, "-m", "cropfollow_tools.cli", *args], env=env)

    def start(self) -> None:
        """Start the process and return once /api/v1/health answers."""
        if self.proc is not None and self.proc.poll() is None:
            raise RuntimeError(f"the server on port {self.port} is already running")
        self.proc = self._spawn(
            [
                "server",
                "run",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
                *(
                    ["--tls-cert", str(self.tls[0]), "--tls-key", str(self.tls[1])]
                    if self.tls
                    else []
                ),
            ]
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                request_json(f"{self.http}/api/v1/health", tls_ca=self.tls_ca)
                return
            except OSError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.stop()
                    raise RuntimeError(
                        f"the server on port {self.port} did not start (its errors are above)"
                    ) from None
                time.sleep(0.05)

    def kill(self) -> None:
        """SIGKILL: the server dies mid-write, as in a power cut."""
        if self.proc is not None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> LocalServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
