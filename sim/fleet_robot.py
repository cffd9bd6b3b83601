"""`cropfollow sim robot`: a simulated robot that works for the fleet server.

It connects as a real robot does (``robot_agent.link``: durable outbox, WebSocket, commands),
reports status, and waits. When an agronomist starts a run (``POST /robots/{id}/runs``) it
drives the row in the simulator with the real agent (``sim.closed_loop.run_loop``), sending
telemetry, interventions and the end of the run, and obeying pause, resume, stop and e-stop
as they come. The row is the shipped scenario of the run's growth stage (``STAGE_SCENARIO``),
a different field per run (seeded by the run id).
"""

from __future__ import annotations

import asyncio
import hashlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from cropfollow import __version__
from robot_agent.fleet import FleetReporter
from robot_agent.link import LinkClient, Outbox
from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL, LoopSpec, run_loop
from sim.scenario import load_scenario

STAGE_SCENARIO = {"early": "early-straight", "late": "late-curved"}  # the shipped rows
IDLE_STATUS_S = 1.0  # an idle robot says it is alive this often
DRAIN_TIMEOUT_S = 30.0  # at exit, wait this long for the outbox to reach the server


@dataclass(frozen=True)
class SimRobotSpec:
    server: str  # http://host:port
    robot_id: int
    key: str
    outbox: Path
    perception: str = "noise"
    model_path: Path = DEFAULT_MODEL
    key_paths: tuple[Path, ...] = (DEFAULT_KEY,)
    row_length_m: float = 50.0
    runs: int | None = None  # stop after this many runs (None: serve until interrupted)
    battery_pct: float = 100.0


def model_version(spec: SimRobotSpec) -> str:
    """The version this robot reports: the package's, marked when the error model stands in."""
    from cropfollow.modelpack import load_public_key, open_package

    pkg = open_package(spec.model_path, [load_public_key(p) for p in spec.key_paths])
    version = pkg.manifest.version
    return version if spec.perception == "model" else f"{version}+noise-model"


def _ws_url(server: str) -> str:
    if server.startswith("https://"):
        return "wss://" + server[len("https://") :]
    if server.startswith("http://"):
        return "ws://" + server[len("http://") :]
    raise ValueError(f"--server must start with http:// or https://, got {server!r}")


def serve(spec: SimRobotSpec, stop: threading.Event | None = None, log=print) -> int:  # type: ignore[no-untyped-def]
    """Serve runs until ``spec.runs`` are done or ``stop`` is set; returns the runs driven."""
    stop = stop or threading.Event()
    outbox = Outbox(spec.outbox)
    reporter = FleetReporter(
        outbox, model_version(spec), f"cropfollow-sim {__version__}", battery_pct=spec.battery_pct
    )
    client = LinkClient(
        _ws_url(spec.server),
        spec.robot_id,
        spec.key,
        outbox,
        on_command=reporter.handle,
        agent_version=reporter.agent_version,
    )
    reporter.attach(client.notify)
    loop = asyncio.new_event_loop()
    link_stop = asyncio.Event()
    failure: list[BaseException] = []

    def link_thread() -> None:
        try:
            loop.run_until_complete(client.run(link_stop))
        except BaseException as exc:  # a refused key: say so and stop serving
            failure.append(exc)
            stop.set()

    thread = threading.Thread(target=link_thread, daemon=True)
    thread.start()
    reporter.status()
    done, last_status = 0, 0.0
    try:
        while not stop.is_set() and (spec.runs is None or done < spec.runs):
            order = reporter.take_run()
            if order is None:
                if time.monotonic() - last_status >= IDLE_STATUS_S:
                    reporter.status()
                    last_status = time.monotonic()
                stop.wait(0.05)
                continue
            a = order.args
            seed = int.from_bytes(hashlib.sha256(a.run_id.encode()).digest()[:4], "big")
            log(f"run {a.run_id}: row {a.row}, {a.growth_stage} stage, {a.speed_mps} m/s")
            result = run_loop(
                LoopSpec(
                    scenario=load_scenario(STAGE_SCENARIO[a.growth_stage]),
                    speed_mps=a.speed_mps,
                    distance_m=spec.row_length_m,
                    seed=seed,
                    perception=spec.perception,
                    model_path=spec.model_path,
                    key_paths=spec.key_paths,
                ),
                fleet=reporter,
            )
            reporter.end_run(result.distance_m, result.end_reason)
            done += 1
            log(
                f"run {a.run_id}: {result.end_reason} after {result.distance_m:.1f} m, "
                f"{len(result.interventions)} intervention(s)"
            )
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while outbox.depth() and time.monotonic() < deadline and not failure:
            time.sleep(0.05)
    finally:
        loop.call_soon_threadsafe(link_stop.set)
        thread.join(10)
        outbox.close()
    if failure:
        raise failure[0]
    return done
