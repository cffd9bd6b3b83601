"""Small packages, broken networks, a local package server with Range / If-Range / ETag and
its failure modes, and an updater wired to recording callbacks: what the updater's tests
share (tests/robot_agent/updater)."""

from __future__ import annotations

import hashlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from cropfollow.modelpack import SelfTestVectors, load_public_key, write_keypair
from robot_agent.ota_types import Verdict
from robot_agent.perception import make_session
from robot_agent.updater import Candidate, Deploy, Updater, UpdaterConfig, UpdateReport
from tests.fleet import TINY_IO, package_bytes, tiny_network
from training.packaging import make_test_vectors

ROBOT_KEY = "robot-key-for-tests"
WIDTH, HEIGHT = 32, 24  # tests.fleet.package_bytes' input


# -- networks and packages ------------------------------------------------------------------


def broken_network(kind: str) -> bytes:
    """A network with the tiny one's input and outputs that loads and runs but is wrong:
    ``constant`` (φ = 0.5 whatever the frame), ``nan``, or ``mirrored`` (φ → −φ)."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, HEIGHT, WIDTH])
    outs = [
        helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N"])
        for n in ("heading_deg", "distance_ratio")
    ]
    init = [
        helper.make_tensor("axes", TensorProto.INT64, [3], [1, 2, 3]),
        helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
        helper.make_tensor("half", TensorProto.FLOAT, [], [0.5]),
        helper.make_tensor("minus_one", TensorProto.FLOAT, [], [-1.0]),
    ]
    mean = helper.make_node("ReduceMean", ["image", "axes"], ["mean"], keepdims=0)
    ratio = helper.make_node("Sigmoid", ["mean"], ["distance_ratio"])
    if kind == "constant":
        head = [
            helper.make_node("Mul", ["mean", "zero"], ["zeroed"]),
            helper.make_node("Add", ["zeroed", "half"], ["heading_deg"]),
        ]
    elif kind == "nan":
        head = [
            helper.make_node("Abs", ["mean"], ["abs"]),
            helper.make_node("Sub", ["minus_one", "abs"], ["negative"]),
            helper.make_node("Sqrt", ["negative"], ["heading_deg"]),  # sqrt(< 0) = NaN
        ]
    elif kind == "mirrored":
        head = [helper.make_node("Neg", ["mean"], ["heading_deg"])]
    else:
        raise ValueError(f"unknown broken network {kind!r}")
    used = {i for n in (mean, ratio, *head) for i in n.input}
    init = [t for t in init if t.name in used]
    graph = helper.make_graph([mean, ratio, *head], kind, [x], outs, initializer=init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def candidate_frames(n: int = 8, seed: int = 0) -> np.ndarray:
    """RGB frames from dark to bright (the tiny network's φ is the mean normalised pixel)."""
    rng = np.random.default_rng(seed)
    base = np.linspace(10, 245, n)[:, None, None, None]
    noise = rng.normal(0, 12, (n, HEIGHT, WIDTH, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def vectors_for(network: bytes) -> SelfTestVectors:
    return make_test_vectors(make_session(network, 1), TINY_IO, candidate_frames())


def make_package(
    key: Path,
    version: str,
    network: bytes | None = None,
    vectors: SelfTestVectors | str | None = "own",
    **manifest: object,
) -> bytes:
    """A signed tiny package; its test vectors are its own network's unless given (the good
    network's vectors beside a broken network), or none with ``vectors=None``."""
    net = tiny_network() if network is None else network
    if vectors == "own":
        vectors = vectors_for(net)
    extra = dict(manifest)
    if vectors is not None:
        assert isinstance(vectors, SelfTestVectors)
        extra["test_vectors"] = vectors.model_dump()
    return package_bytes(key, version, net, **extra)


@dataclass
class Keys:
    private: Path
    public: Path

    def trusted(self) -> list[Any]:
        return [load_public_key(self.public)]


def keypair(directory: Path, name: str = "signing") -> Keys:
    return Keys(*write_keypair(directory, name))


def deploy_for(data: bytes, version: str, generation: int = 1, **kw: Any) -> Deploy:
    return Deploy(
        version=version,
        sha256=hashlib.sha256(data).hexdigest(),
        bytes=len(data),
        url=f"/api/v1/models/{version}/download",
        rollout_id=kw.pop("rollout_id", 7),
        generation=generation,
        **kw,
    )


# -- the package server ---------------------------------------------------------------------


@dataclass
class ServerMode:
    ignore_range: bool = False  # always answers 200 with the whole file
    change_etag_after: int | None = None  # requests served before the ETag changes
    drop_after_bytes: int | None = None  # close the connection after this many body bytes, once
    chunk_bytes: int = 1024
    replace_after: int | None = None  # requests served before the file is replaced (new ETag)
    replacement: bytes = b""
    bad_206: bool = False  # answers a range with 206 from byte 0 under another ETag (broken)
    chunk_delay_s: float = 0.0  # between chunks: makes a download take time


@dataclass
class Served:
    method: str
    path: str
    headers: dict[str, str]
    status: int


class PackageServer:
    """A loopback HTTP server for ``{path: bytes}``, with ``ServerMode``'s faults."""

    def __init__(self, files: dict[str, bytes], mode: ServerMode | None = None) -> None:
        self.files = files
        self.mode = mode or ServerMode()
        self.requests: list[Served] = []
        self._dropped = False
        owner = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            disable_nagle_algorithm = True  # 1 KB chunks would wait on delayed ACKs

            def log_message(self, *args: object) -> None:  # quiet in tests
                pass

            def do_GET(self) -> None:
                owner._serve(self)

        class Server(ThreadingHTTPServer):
            def handle_error(self, request: object, client_address: object) -> None:
                pass  # a robot killed mid-download breaks the pipe: expected here

        self.httpd = Server(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
        )
        self.thread.start()

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def etag(self, body: bytes) -> str:
        n = len(self.requests)
        gen = 0 if self.mode.change_etag_after is None or n < self.mode.change_etag_after else n
        return f'"{hashlib.sha256(body).hexdigest()[:16]}-{gen}"'

    def _serve(self, h: BaseHTTPRequestHandler) -> None:
        headers = {k.lower(): v for k, v in h.headers.items()}
        body = self.files.get(h.path)
        if self.mode.replace_after is not None and len(self.requests) >= self.mode.replace_after:
            body = self.mode.replacement if body is not None else None
        if headers.get("authorization") != f"Bearer {ROBOT_KEY}":
            status, payload, extra = 401, b"robot key required", {}
        elif body is None:
            status, payload, extra = 404, b"no such model", {}
        else:
            etag = self.etag(body)
            status, payload, extra = 200, body, {"ETag": etag, "Accept-Ranges": "bytes"}
            rng = headers.get("range")
            if rng and self.mode.bad_206:
                status, extra["ETag"] = 206, '"another"'
                extra["Content-Range"] = f"bytes 0-{len(body) - 1}/{len(body)}"
            elif rng and not self.mode.ignore_range and headers.get("if-range") == etag:
                start = int(rng.removeprefix("bytes=").split("-")[0])
                if start >= len(body):
                    status, payload, extra = 416, b"", {"Content-Range": f"bytes */{len(body)}"}
                else:
                    status, payload = 206, body[start:]
                    extra["Content-Range"] = f"bytes {start}-{len(body) - 1}/{len(body)}"
        self.requests.append(Served("GET", h.path, headers, status))
        h.send_response(status)
        for k, v in extra.items():
            h.send_header(k, v)
        h.send_header("Content-Length", str(len(payload)))
        h.end_headers()
        sent = 0
        m = self.mode
        for start in range(0, len(payload), m.chunk_bytes):
            chunk = payload[start : start + m.chunk_bytes]
            if (
                m.drop_after_bytes is not None
                and not self._dropped
                and sent + len(chunk) > m.drop_after_bytes
            ):
                self._dropped = True
                h.wfile.write(chunk[: m.drop_after_bytes - sent])
                h.wfile.flush()
                h.close_connection = True
                h.connection.shutdown(2)  # the link drops mid-body
                return
            h.wfile.write(chunk)
            sent += len(chunk)
            if m.chunk_delay_s:
                time.sleep(m.chunk_delay_s)

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


# -- an updater with recording callbacks ----------------------------------------------------


class ScriptedCheck:
    """A shadow check or probation watch: pending ``pending_for`` times, then ``final``."""

    def __init__(self, final: Verdict, pending_for: int = 0) -> None:
        self.final = final
        self.pending_for = pending_for
        self.asked = 0

    def verdict(self) -> Verdict:
        self.asked += 1
        return Verdict("pending") if self.asked <= self.pending_for else self.final


PASS = Verdict("pass", "checked")


@dataclass
class Robot:
    """The agent's side of the callbacks: what a test sets and reads."""

    run_active: bool = False
    idle: bool = True
    shadow: Callable[[Candidate], Any] = lambda c: ScriptedCheck(PASS)
    probation: Callable[[Candidate], Any] = lambda c: ScriptedCheck(PASS)
    reports: list[UpdateReport] = field(default_factory=list)
    activated: list[str] = field(default_factory=list)
    during_activation: Callable[[Candidate], None] | None = None

    def states(self, version: str | None = None) -> list[str]:
        return [r.state for r in self.reports if version is None or r.version == version]

    def on_activate(self, c: Candidate) -> None:
        from robot_agent.perception import Perception

        Perception(c.package, threads=1)  # the agent loads it: must not raise
        self.activated.append(c.ref.version)
        if self.during_activation is not None:
            self.during_activation(c)


def make_updater(
    root: Path, server: PackageServer, keys: Keys, robot: Robot, **config: Any
) -> Updater:
    return Updater(
        root,
        base_url=server.base_url,
        robot_key=ROBOT_KEY,
        trusted_keys=keys.trusted(),
        report=robot.reports.append,
        run_active=lambda: robot.run_active,
        can_activate=lambda: robot.idle,
        start_shadow=lambda c: robot.shadow(c),
        start_probation=lambda c: robot.probation(c),
        on_activate=robot.on_activate,
        config=UpdaterConfig(retry_backoff_s=0.01, progress_every_s=0.0, **config),
    )


def drive(
    u: Updater, until: Callable[[], bool] | None = None, timeout_s: float = 15.0
) -> str | None:
    """Step ``u`` until ``until()`` (default: the deploy ends), waiting on its worker."""
    stop = until or (lambda: not u.busy)
    deadline = time.monotonic() + timeout_s
    while True:
        u.step()
        if stop():
            return u.state
        if time.monotonic() > deadline:
            raise AssertionError(f"updater stuck in {u.state}: {u.record.detail}")
        u.wait_worker(0.05)
