"""The fleet server for tests: a real server on a real SQLite file per test (a copy of one
made per session), with one user of each role and two robots; helpers that make real model packages; a live server process."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.db import Database
from app.main import create_app
from app.services.people import create_user
from app.services.robots import create_robot
from cropfollow.modelpack import write_keypair
from cropfollow_tools.local_server import LocalServer, settings_env

SECRET = "test-secret-0123456789-abcdefghijklmnopqrstuvwxyz"  # 36 distinct characters
PASSWORD = "correct horse battery"


@dataclass
class Fleet:
    client: TestClient
    settings: Settings
    tokens: dict[str, str]  # role → bearer token
    robot_id: int
    robot_key: str
    other_robot_id: int
    other_robot_key: str
    signing_key: Path  # private key trusted by this server

    def auth(self, role: str) -> dict[str, str]:
        token = {"robot": self.robot_key}.get(role) or self.tokens.get(role)
        return {"Authorization": f"Bearer {token}"} if token else {}

    @property
    def db(self) -> Database:
        return self.client.app.state.db  # type: ignore[attr-defined]


def make_settings(tmp_path: Path, **extra: object) -> Settings:
    _private, public = write_keypair(tmp_path / "keys", "signing")
    return Settings(db=tmp_path / "fleet.db", secret=SECRET, trusted_keys=[public], **extra)  # type: ignore[arg-type]


@dataclass(frozen=True)
class FleetTemplate:
    """A database with one user of each role, two robots and live tokens, made once per
    session: argon2 costs about 0.3 s a hash here, and every fleet test needs six."""

    db: Path
    tokens: dict[str, str]
    robots: tuple[tuple[int, str], tuple[int, str]]  # (id, key) of r1 and r2


@pytest.fixture(scope="session")
def fleet_template(tmp_path_factory: pytest.TempPathFactory) -> FleetTemplate:
    settings = make_settings(tmp_path_factory.mktemp("fleet-template"))
    app = create_app(settings)
    with TestClient(app) as client:
        db: Database = app.state.db
        with db.write() as conn:
            for role in ("admin", "agronomist", "viewer"):
                create_user(conn, role, role, PASSWORD)
            robot, key = create_robot(conn, "r1", SECRET)
            other, other_key = create_robot(conn, "r2", SECRET)
        tokens = {}
        for role in ("admin", "agronomist", "viewer"):  # through the real login route
            r = client.post("/api/v1/auth/token", data={"username": role, "password": PASSWORD})
            assert r.status_code == 200, r.text
            tokens[role] = r.json()["access_token"]
    return FleetTemplate(settings.db, tokens, ((robot["id"], key), (other["id"], other_key)))


@pytest.fixture
def fleet(tmp_path: Path, fleet_template: FleetTemplate) -> Iterator[Fleet]:
    """A fresh copy of the template database behind a real app: each test's own rows."""
    settings = make_settings(tmp_path)
    with (
        contextlib.closing(sqlite3.connect(fleet_template.db)) as src,
        contextlib.closing(sqlite3.connect(settings.db)) as dst,
    ):
        src.backup(dst)  # reads the template's WAL too: a consistent snapshot
    app = create_app(settings)
    (robot_id, key), (other_id, other_key) = fleet_template.robots
    with TestClient(app) as client:
        yield Fleet(
            client,
            settings,
            dict(fleet_template.tokens),
            robot_id,
            key,
            other_id,
            other_key,
            tmp_path / "keys" / "signing.key",
        )


def tiny_network(width: int = 32, height: int = 24, input_name: str = "image") -> bytes:
    """A real ONNX network with the package's declared input and the two outputs."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["N", 3, height, width])
    outs = [
        helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N"])
        for n in ("heading_deg", "distance_ratio")
    ]
    axes = helper.make_tensor("axes", TensorProto.INT64, [3], [1, 2, 3])
    nodes = [
        helper.make_node("ReduceMean", [input_name, "axes"], ["heading_deg"], keepdims=0),
        helper.make_node("Sigmoid", ["heading_deg"], ["distance_ratio"]),
    ]
    graph = helper.make_graph(nodes, "tiny", [x], outs, initializer=[axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


# tiny_network()'s input and outputs as a manifest declares them
TINY_IO: dict[str, Any] = {
    "input": {
        "width": 32,
        "height": 24,
        "channel_order": "RGB",
        "layout": "NCHW",
        "scale": "x / 255",
        "mean_rgb": [0.485, 0.456, 0.406],
        "std_rgb": [0.229, 0.224, 0.225],
    },
    "input_name": "image",
    "outputs": [
        {"name": "heading_deg", "unit": "deg"},
        {"name": "distance_ratio", "unit": "1"},
    ],
}


def package_bytes(
    private_key_path: Path, version: str, network: bytes | None = None, **manifest: object
) -> bytes:
    from cropfollow.modelpack import load_private_key, pack

    fields = {
        "name": "cropfollow-perception",
        "version": version,
        "created_utc": "2026-12-13T00:00:00Z",
        "architecture": "test",
        "variant": "combined",
        "precision": "fp32",
        "network": "model.onnx",
        **TINY_IO,
        "training": {"data": "test"},
        "metrics": {"val_heading_l1_deg": 2.0},
    }
    fields.update(manifest)
    net = tiny_network() if network is None else network
    return pack(fields, {"model.onnx": net}, load_private_key(private_key_path))


class LiveServer(LocalServer):
    """The server of a test's ``Settings`` (its database, secret and trusted keys) as a real
    process on a free loopback port: for streams and the robot-side link client, which need
    a real socket. The project's one launcher (``cropfollow_tools.local_server``), configured
    from the settings the ``fleet`` fixture made."""

    def __init__(self, settings: Settings, port: int = 0) -> None:
        super().__init__(settings.db, port, settings_env(settings))

    def _spawn(self, args: list[str]) -> ForkedServer:
        # Forked from a server that has imported the app already: a start to the first
        # health answer took 0.9–1.0 s here against 3.3–3.5 s for a fresh interpreter, which
        # must import FastAPI and the app first (the forkserver's own start, once per test
        # session, 2.9 s); the child is still a process of its own (killable, no GIL shared).
        return ForkedServer(args, self.env)


FORKSERVER_PRELOAD = ["cropfollow_tools.cli", "app.main", "app.cli", "uvicorn"]


def _serve(args: list[str], env: dict[str, str]) -> None:
    os.environ.clear()
    os.environ.update(env)
    from cropfollow_tools.cli import main

    sys.exit(main(args))


class ForkedServer:
    """`cropfollow ARGS…` in a child of a forkserver, with Popen's process control."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(FORKSERVER_PRELOAD)
        self._proc = ctx.Process(target=_serve, args=(args, dict(env)), daemon=True)
        self._proc.start()

    def poll(self) -> int | None:
        return self._proc.exitcode

    def send_signal(self, sig: int) -> None:
        if self._proc.pid is not None and self._proc.exitcode is None:
            os.kill(self._proc.pid, sig)

    def terminate(self) -> None:
        self._proc.terminate()

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired("cropfollow server", timeout or 0.0)
        return self._proc.exitcode


@pytest.fixture
def live(fleet: Fleet) -> Iterator[LiveServer]:
    """A server process on the same database as ``fleet`` (its users, tokens and robots)."""
    with LiveServer(fleet.settings) as server:
        yield server
