"""`cropfollow agent …` and `cropfollow model verify|info`: the onboard agent's commands.

argparse only at import time; each handler imports what it runs (onnxruntime, the estimator).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cropfollow.cli import Groups, Subparsers


def register(sub: Subparsers, groups: Groups) -> None:
    agent = sub.add_parser(
        "agent",
        help="the onboard agent: run the robot process, replay recorded runs",
        description="The onboard agent: run a real robot from its config, or replay run logs.",
    )
    agent_sub = agent.add_subparsers(dest="agent_command", metavar="ACTION", required=True)
    p = agent_sub.add_parser(
        "replay",
        help="re-run estimation (and perception) on a run log and diff",
        description=(
            "Feed a run log's estimator inputs and perception results through the estimator "
            "again and diff the states against the log (process replay); with --model, also "
            "re-run perception on the logged frames and diff its outputs. Exit 1 when the "
            "estimation differs."
        ),
    )
    p.add_argument("log", type=Path, metavar="LOG.mcap")
    p.add_argument("--model", type=Path, metavar="PACKAGE", help="re-run this model on the frames")
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.set_defaults(handler=_cmd_agent_replay)
    p = agent_sub.add_parser(
        "run",
        help="run the robot process on real hardware from a robot.toml",
        description=(
            "Run the robot process (robot_agent.robot) with the hardware adapters, model, "
            "limits and fleet link that CONFIG names (docs/robot.md lists every key). Without "
            "a [fleet] table it drives one run alone, for --duration seconds or until Ctrl-C; "
            "with one it serves the fleet's run orders until Ctrl-C. Each run writes an MCAP "
            "run log to [robot] log_dir."
        ),
    )
    p.add_argument("--config", type=Path, required=True, metavar="ROBOT.toml")
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="alone: end the run after this many seconds (default: until Ctrl-C)",
    )
    p.set_defaults(handler=_cmd_agent_run)

    model_sub = groups["model"]
    p = model_sub.add_parser(
        "verify",
        help="verify a package: signature, checksums, manifest, network input",
        description=(
            "Check PACKAGE against the trusted public key(s): signature, every checksum, a "
            "complete manifest, and that the network loads, takes the declared input and gives "
            "finite outputs. Exit 1 with the reason when any check fails."
        ),
    )
    p.add_argument("package", type=Path, metavar="PACKAGE")
    p.add_argument(
        "--key",
        type=Path,
        action="append",
        required=True,
        metavar="NAME.pub",
        help="trusted public key (repeatable)",
    )
    p.set_defaults(handler=_cmd_model_verify)
    p = model_sub.add_parser(
        "info",
        help="print a package's manifest (after verifying it)",
        description="Verify PACKAGE and print its version, variant, input, outputs, training data and metrics.",
    )
    p.add_argument("package", type=Path, metavar="PACKAGE")
    p.add_argument("--key", type=Path, action="append", required=True, metavar="NAME.pub")
    p.add_argument("--json", action="store_true", help="print the whole manifest as JSON")
    p.set_defaults(handler=_cmd_model_info)


def _cmd_agent_replay(args: argparse.Namespace) -> int:
    from robot_agent.replay import replay

    perceiver = None
    if args.model:
        from robot_agent.agent import model_perceiver
        from robot_agent.perception import Perception

        if not args.key:
            raise ValueError("--model needs --key NAME.pub (the key that signed the package)")
        perceiver = model_perceiver(Perception.from_file(args.model, args.key, threads=1))
    report = replay(args.log, perceiver)
    for line in report.lines():
        print(line)
    return 0 if report.identical else 1


def _cmd_agent_run(args: argparse.Namespace) -> int:
    import signal
    import threading

    from robot_agent.robot import run_configured
    from robot_agent.robot_config import load_robot_config

    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be positive, got {args.duration}")
    cfg = load_robot_config(args.config)
    stop = threading.Event()
    main = threading.current_thread() is threading.main_thread()
    # Ctrl-C ends the run cleanly: the drive stopped, the run log closed, the outbox drained
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set()) if main else None
    try:
        report = run_configured(cfg, duration_s=args.duration, stop=stop)
    finally:
        if main:
            signal.signal(signal.SIGINT, previous)
    for line in report.lines():
        print(line)
    return 0


def _verified(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from cropfollow.camera import Camera
    from cropfollow.keypoints import CameraGeometry
    from cropfollow.modelpack import load_public_key, open_package
    from robot_agent.perception import Perception

    package = open_package(args.package, [load_public_key(k) for k in args.key])
    # verifying a keypoint package checks the package, not a robot: its smoke test decodes
    # with the default camera 10° down (any camera gives finite numbers or the blind result)
    geometry = (
        CameraGeometry(Camera.default(), 0.0, 10.0)
        if package.manifest.family == "keypoints"
        else None
    )
    return Perception(package, threads=1, geometry=geometry)


def _cmd_model_verify(args: argparse.Namespace) -> int:
    from cropfollow.modelpack import PackageError

    try:
        perception = _verified(args)
    except PackageError as exc:
        print(f"cropfollow model verify: REFUSED {args.package}: {exc}", file=sys.stderr)
        return 1
    m = perception.package.manifest
    print(
        f"OK {args.package}: {m.name} {m.version} ({m.family}, {m.variant}, {m.precision}), "
        f"signed by {m.signer}"
    )
    return 0


def _cmd_model_info(args: argparse.Namespace) -> int:
    import json

    from cropfollow.modelpack import PackageError

    try:
        m = _verified(args).package.manifest
    except PackageError as exc:
        print(f"cropfollow model info: REFUSED {args.package}: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(m.model_dump(), indent=2))
        return 0
    inp = m.input
    print(
        f"{m.name} {m.version}  ({m.architecture}; {m.family}, {m.variant}, {m.precision}), "
        f"created {m.created_utc}, signer {m.signer}"
    )
    print(
        f"input  {m.input_name}: RGB {inp['width']}x{inp['height']}, mean {inp['mean_rgb']}, std {inp['std_rgb']}"
    )
    print("outputs " + ", ".join(f"{o.name} [{o.unit}]" for o in m.outputs))
    print(f"training data {m.training.get('data')}, epochs {m.training.get('epochs_trained')}")
    for k, v in m.metrics.items():
        print(f"metric {k}: {v}")
    return 0
