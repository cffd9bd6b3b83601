"""`cropfollow bench …`: time a stage on this machine and print median and spread over repeats.

argparse only at import time; each handler imports its benchmark (torch, onnxruntime, the
renderer, a server process) when it runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cropfollow.cli import Groups, Subparsers, parse_size

# The default: the late-season scenarios, under the closed canopy where LiDAR guidance is used.
LIDAR_SCENARIOS = ["late-straight", "late-curved", "late-gaps", "late-weeds-occlusion"]


def register(sub: Subparsers, groups: Groups) -> None:
    bench = sub.add_parser(
        "bench",
        help="benchmarks (median and spread over repeats)",
        description="Time a stage on this machine and print median, min and max over repeats.",
    )
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="STAGE", required=True)
    p = bench_sub.add_parser(
        "label",
        help="labelling throughput: annotations per second",
        description="Label the same synthetic annotations REPEATS times; report per annotation.",
    )
    p.add_argument("--count", type=int, default=500, help="annotations per repeat (default 500)")
    p.add_argument("--repeats", type=int, default=7, help="repeats (default 7)")
    p.set_defaults(handler=_cmd_bench_label)
    p = bench_sub.add_parser(
        "render",
        help="renderer frames per second on one core, per scenario",
        description=(
            "Render FRAMES driving poses per repeat for each scenario of the suite on one core; "
            "print median, min and max frames/s over repeats and per-frame p50/p99."
        ),
    )
    p.add_argument(
        "--suite", default="standard", metavar="NAME", help="scenarios (default: standard)"
    )
    p.add_argument("--frames", type=int, default=200, help="frames per repeat (default 200)")
    p.add_argument("--repeats", type=int, default=5, help="repeats (default 5)")
    p.add_argument(
        "--look",
        choices=("scenario", "classic", "field", "both"),
        default="scenario",
        help=(
            "renderer look: each scenario's own (default), classic, field, or both side by "
            "side on the same poses"
        ),
    )
    p.set_defaults(handler=_cmd_bench_render)
    p = bench_sub.add_parser(
        "perception",
        help="perception latency p50/p95, FP32 and INT8",
        description=(
            "Time one frame through preprocessing and the network (both outputs) with "
            "onnxruntime on THREADS threads, for the FP32 and INT8 networks of an export "
            "folder or a package. Target: ≤ 20 ms p50 with INT8 on 2 cores."
        ),
    )
    p.add_argument(
        "--export",
        type=Path,
        metavar="DIR",
        help="an export folder (model.fp32.onnx, model.int8.onnx)",
    )
    p.add_argument(
        "--package",
        type=Path,
        metavar="MODEL.cfpkg",
        help="a package instead: its main network, and main then one-row network where it has "
        "one (the work of a frame where one row is missing); needs --key",
    )
    p.add_argument(
        "--key",
        type=Path,
        action="append",
        metavar="NAME.pub",
        help="a key --package verifies with",
    )
    p.add_argument("--frames", type=int, default=200, help="timed frames per network (default 200)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")
    p.set_defaults(handler=_cmd_bench_perception)
    p = bench_sub.add_parser(
        "agent",
        help="frame-to-command latency of the agent in real-time mode",
        description=(
            "Run the agent in real-time mode (perception thread, control loop on the wall "
            "clock) against the simulator stepping at real time in its own thread, for SECONDS; "
            "print p50/p99 of frame capture → motor command and of the control step. "
            "Target: ≤ 50 ms p99 with the shipped model."
        ),
    )
    p.add_argument("--scenario", default="late-straight", metavar="NAME|FILE")
    p.add_argument("--seconds", type=float, default=20.0, help="default 20")
    p.add_argument("--perception", choices=("model", "noise"), default="model")
    p.add_argument("--model", type=Path, metavar="PACKAGE", help="default: the shipped model")
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.add_argument("--metrics", type=Path, metavar="metrics.json", help="noise mode's source")
    p.set_defaults(handler=_cmd_bench_agent)
    p = bench_sub.add_parser(
        "lidar",
        help="accuracy and speed of the LiDAR baseline's row fit",
        description=(
            "Place the robot at COUNT random poses in each scenario's field, scan, fit the rows "
            "with and without a prior (as the estimator gives it) and print the mean L1 error "
            "in heading and d against the truth, failures, and milliseconds per fit."
        ),
    )
    p.add_argument("--scenario", action="append", metavar="NAME|FILE", help="(repeatable)")
    p.add_argument("--count", type=int, default=40, help="poses per scenario (default 40)")
    p.set_defaults(handler=_cmd_bench_lidar)
    p = bench_sub.add_parser(
        "control",
        help="MPC step p50/p99 and its cost gap to the exact nonlinear optimum",
        description=(
            "Run the MPC along a drive-like sequence of STEPS filtered states; print p50/p99 "
            "of one step and the gap of its cost to the exact optimum from scipy (SLSQP). "
            "Targets: ≤ 5 ms p99, gap ≤ 1%."
        ),
    )
    p.add_argument("--steps", type=int, default=1000, help="MPC steps timed (default 1000)")
    p.add_argument(
        "--gap-states", type=int, default=100, help="steps also solved exactly (default 100)"
    )
    p.add_argument(
        "--backend", choices=("dense", "osqp", "cvxpy"), default="dense", help="default dense"
    )
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=_cmd_bench_control)
    p = bench_sub.add_parser(
        "ingest",
        help="telemetry ingest: many robot links on loopback, with a server restart",
        description=(
            "Start a fleet server process on a temporary database, connect ROBOTS robot links "
            "(each with a durable outbox) and a tablet event stream, offer RATE telemetry "
            "messages/s for SECONDS, kill and restart the server halfway, then drain. Prints "
            "acked messages/s (median, min, max per second), outbox-to-storage latency "
            "p50/p95/p99, and the lost and duplicated counts read from the database."
        ),
    )
    p.add_argument("--robots", type=int, default=20, help="robot links (default 20)")
    p.add_argument("--rate", type=float, default=6000.0, help="messages/s offered (default 6000)")
    p.add_argument("--seconds", type=float, default=20.0, help="producing time (default 20)")
    p.add_argument("--no-restart", action="store_true", help="do not restart the server")
    p.add_argument(
        "--login-flood",
        type=int,
        default=0,
        metavar="N",
        help="N parallel wrong-password login loops for one user beside the load (default 0)",
    )
    p.add_argument(
        "--pairs",
        type=int,
        default=0,
        metavar="K",
        help="with --login-flood: K pairs of runs without and with the flood, one after the "
        "other, and their e-stop latencies compared (no restart run)",
    )
    p.add_argument("--json", type=Path, metavar="OUT.json", help="also write the figures here")
    p.set_defaults(handler=_cmd_bench_ingest)
    p = bench_sub.add_parser(
        "ui",
        help="the tablet app in headless Chromium under the ingest load: e-stop, status, frames",
        description=(
            "Start a fleet server process, connect ROBOTS robot links (LOADED of them offering "
            "RATE telemetry messages/s in all) and drive the app in headless Chromium: TAPS "
            "e-stop taps → the robot's command handler and → the button showing done, a robot's "
            "status → its card on the fleet screen, and the fleet screen's frame time with "
            "ROBOTS cards for SECONDS; p50/p95/p99 per repeat, median and spread over REPEATS. "
            "Target: tap → handler ≤ 250 ms p99."
        ),
    )
    p.add_argument("--robots", type=int, default=100, help="robot links and cards (default 100)")
    p.add_argument(
        "--loaded", type=int, default=20, help="of them producing telemetry (default 20)"
    )
    p.add_argument("--rate", type=float, default=6000.0, help="messages/s offered (default 6000)")
    p.add_argument("--taps", type=int, default=30, help="e-stop taps per repeat (default 30)")
    p.add_argument(
        "--seconds", type=float, default=20.0, help="on the fleet screen per repeat (default 20)"
    )
    p.add_argument("--repeats", type=int, default=3, help="repeats (default 3)")
    p.add_argument("--json", type=Path, metavar="OUT.json", help="also write the figures here")
    p.set_defaults(handler=_cmd_bench_ui)
    p = bench_sub.add_parser(
        "train",
        help="training speed, fp32 against bf16 autocast",
        description=(
            "Time training steps (forward, backward, Adam) of the perception model on random "
            "images, fp32 and bf16 autocast interleaved; print median, min and max ms per image "
            "and their ratio."
        ),
    )
    p.add_argument("--model", choices=("separate", "combined"), default="combined")
    p.add_argument("--input-size", default="160x120", metavar="WxH", help="default 160x120")
    p.add_argument("--batch-size", type=int, default=32, help="default 32")
    p.add_argument("--steps", type=int, default=3, help="steps per repeat (default 3)")
    p.add_argument("--repeats", type=int, default=5, help="repeats (default 5)")
    p.set_defaults(handler=_cmd_bench_train)
    p = bench_sub.add_parser(
        "shadow",
        help="two model packages on the same live frames: the shadow check's thresholds",
        description=(
            "For each scenario, the agent drives a simulated row with ACTIVE steering while "
            "CANDIDATE runs in shadow on the same frames, then the other way round; prints "
            "|Δφ| and |Δd| between them, against the truth and against the EKF's prediction "
            "(p50/p95/p99), σ, latency, the thresholds this implies, and the shadow check's "
            "verdict on the candidate and on made-bad versions of it (mirrored, constant, NaN, "
            "10x slow)."
        ),
    )
    p.add_argument("--active", type=Path, metavar="PACKAGE", help="default: the shipped model")
    p.add_argument("--candidate", type=Path, metavar="PACKAGE", required=True)
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.add_argument(
        "--suite", default="standard", metavar="NAME", help="scenarios (default: standard)"
    )
    p.add_argument(
        "--frames", type=int, default=40, help="frames per scenario and direction (default 40)"
    )
    p.set_defaults(handler=_cmd_bench_shadow)
    p = bench_sub.add_parser(
        "closed-loop",
        help="closed-loop real-time factor per mode, and a sweep's time on 1, 2, … workers",
        description=(
            "Run one closed-loop run of DISTANCE metres per mode REPEATS times in this process "
            "(noise: the error model; model: the network on rendered frames; oracle; lidar) "
            "and print median, min and max of the real-time factor, per wall second and per "
            "CPU second (per core); then time a sweep of RUNS runs on 1 worker (in this "
            "process) and on each of WORKERS worker processes, with its speed against the "
            "serial run's and whether its results equal the serial run's. Targets at "
            "20 FPS, per core: noise ≥ 100x, model ≥ 5x."
        ),
    )
    p.add_argument("--scenario", default="late-straight", metavar="NAME|FILE")
    p.add_argument("--distance", type=float, default=20.0, help="metres a run (default 20)")
    p.add_argument("--repeats", type=int, default=3, help="runs per mode (default 3)")
    p.add_argument(
        "--mode",
        action="append",
        choices=("noise", "model", "oracle", "lidar"),
        help="(repeatable) default: noise, model, oracle",
    )
    p.add_argument("--fps", type=float, default=20.0, help="camera frames/s (default 20)")
    p.add_argument("--speed", type=float, default=0.6, help="m/s (default 0.6)")
    p.add_argument(
        "--inference-threads",
        default=None,
        metavar="N,N,…",
        help="time the model mode at each of these onnxruntime thread counts, taking turns "
        "(default: the robot's 2; a sweep's workers use 1 each)",
    )
    p.add_argument(
        "--workers",
        default=None,
        metavar="N,N,…",
        help="worker counts of the sweep, e.g. 1,2,4 (default: 1, 2, 4, … up to the cores; "
        "0: no sweep)",
    )
    p.add_argument("--sweep-runs", type=int, metavar="RUNS", help="default: twice the most workers")
    p.add_argument(
        "--sweep-mode",
        choices=("noise", "model", "oracle", "lidar"),
        default="noise",
        help="the sweep's runs (default noise)",
    )
    p.add_argument("--sweep-repeats", type=int, default=1, help="per worker count (default 1)")
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="also run the sweep on Ray: auto, local (started here), host:port, ray://host:port",
    )
    p.add_argument("--model", type=Path, metavar="PACKAGE", help="default: the shipped model")
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.add_argument("--metrics", type=Path, metavar="metrics.json", help="noise mode's source")
    p.add_argument("--json", type=Path, metavar="OUT.json", help="also write the figures here")
    p.set_defaults(handler=_cmd_bench_closed_loop)


def _print(lines: list[str]) -> None:
    for line in lines:
        print(line)


def _cmd_bench_label(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.label import bench_label

    _print(bench_label(args.count, args.repeats).lines())
    return 0


def _cmd_bench_render(args: argparse.Namespace) -> int:
    from cropfollow.camera import Camera
    from cropfollow_tools.bench.render import bench_render_suite
    from sim.scenario import suite

    looks = {"scenario": (None,), "both": ("classic", "field")}.get(args.look, (args.look,))
    result = bench_render_suite(
        suite(args.suite), Camera.default(), args.frames, args.repeats, looks
    )
    _print(result.lines())
    return 0


def _cmd_bench_perception(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.perception import bench_package, bench_perception

    if (args.export is None) == (args.package is None):
        raise ValueError(
            "give --export DIR (a folder written by `cropfollow model export`) or --package "
            "MODEL.cfpkg --key NAME.pub, not both"
        )
    if args.package is not None:
        if not args.key:
            raise ValueError("--package needs --key NAME.pub: the public key that signed it")
        _print(bench_package(args.package, args.key, args.frames, args.threads).lines())
        return 0
    _print(bench_perception(args.export, args.frames, args.threads).lines())
    return 0


def _cmd_bench_agent(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.agent import bench_agent
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL
    from sim.scenario import load_scenario

    result = bench_agent(
        load_scenario(args.scenario),
        args.seconds,
        args.perception,
        args.model or DEFAULT_MODEL,
        args.key or [DEFAULT_KEY],
        args.metrics or DEFAULT_METRICS,
    )
    _print(result.lines())
    return 0


def _cmd_bench_lidar(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.lidar import bench_lidar
    from sim.scenario import load_scenario

    for name in args.scenario or LIDAR_SCENARIOS:
        _print(bench_lidar(load_scenario(name), args.count).lines())
    return 0


def _cmd_bench_control(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.control import bench_control

    _print(bench_control(args.steps, args.gap_states, args.seed, args.backend).lines())
    return 0


def _cmd_bench_ingest(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.ingest import bench_ingest, bench_login_flood

    if args.pairs:
        if not args.login_flood:
            raise SystemExit(
                "--pairs compares runs without and with a login flood: give --login-flood N"
            )
        result = bench_login_flood(
            args.robots, args.rate, args.seconds, args.login_flood, args.pairs
        )
        _print(result.lines())
        if args.json:
            args.json.write_text(json.dumps(result.to_json(), indent=2) + "\n")
        return 0 if result.exactly_once else 1
    result = bench_ingest(
        args.robots, args.rate, args.seconds, not args.no_restart, args.login_flood
    )
    _print(result.lines())
    if args.json:
        args.json.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    return 0 if result.exactly_once else 1


def _cmd_bench_ui(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.ui import ESTOP_TARGET_MS, as_json, bench_ui

    result = bench_ui(
        args.robots, args.loaded, args.rate, args.taps, args.seconds, args.repeats, print
    )
    _print(result.lines())
    if args.json:
        args.json.write_text(as_json(result))
    p99 = result.spread("tap_to_handler_ms", "p99")
    lost = sum(r.taps_lost for r in result.repeats)
    return 0 if p99 and p99[2] <= ESTOP_TARGET_MS and not lost else 1


def _cmd_bench_shadow(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.shadow import bench_shadow
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL
    from sim.scenario import suite

    result = bench_shadow(
        args.active or DEFAULT_MODEL,
        args.candidate,
        args.key or [DEFAULT_KEY],
        suite(args.suite),
        args.frames,
    )
    _print(result.lines())
    return 0


def _cmd_bench_train(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.train import bench_train
    from training.model import ModelConfig

    w, h = parse_size(args.input_size)
    result = bench_train(
        ModelConfig(args.model, w, h, True), args.batch_size, args.steps, args.repeats
    )
    _print(result.lines())
    return 0


def _worker_list(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--workers takes worker counts like 1,2,4; got {text!r}") from None
    return [] if counts == [0] else counts


def _thread_list(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(
            f"--inference-threads takes thread counts like 2,1; got {text!r}"
        ) from None


def _cmd_bench_closed_loop(args: argparse.Namespace) -> int:
    from cropfollow_tools.bench.closed_loop import DEFAULT_MODES, bench_closed_loop
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL
    from sim.scenario import load_scenario

    result = bench_closed_loop(
        load_scenario(args.scenario),
        args.distance,
        args.repeats,
        tuple(args.mode or DEFAULT_MODES),
        args.fps,
        args.speed,
        _worker_list(args.workers),
        args.sweep_runs,
        args.sweep_mode,
        args.sweep_repeats,
        args.ray,
        args.model or DEFAULT_MODEL,
        tuple(args.key or [DEFAULT_KEY]),
        args.metrics or DEFAULT_METRICS,
        _thread_list(args.inference_threads),
    )
    _print(result.lines())
    if args.json:
        args.json.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    return 0 if all(t.same_results for t in result.sweeps) else 1
