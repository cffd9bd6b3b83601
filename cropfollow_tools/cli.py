"""The `cropfollow` command: the root parser and ``main``.

Each package registers its own subcommands (``register(sub, groups)`` in its ``cli.py``);
this module assembles them, and adds the commands of the top layer — the benchmarks and the
fleet demo — which use several packages at once. Nothing imports this package.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import app.cli
import cropfollow.cli
import robot_agent.cli
import sim.cli
import training.cli
from cropfollow.cli import Handler, Subparsers
from cropfollow_tools.bench import cli as bench_cli

# Groups that several packages add actions to: name → (help, description). Each is made on
# first use, so it appears in `cropfollow --help` where its first package registers.
SHARED_GROUPS = {
    "sim": (
        "the simulator: scenarios, datasets, closed-loop runs, simulated robots",
        "The simulated field: scenario files, contact sheets, training data, closed-loop runs "
        "of the real agent, and simulated robots for a fleet server.",
    ),
    "model": (
        "export, pack, verify and inspect model packages",
        "Model packages: one signed file with the ONNX network and its manifest.",
    ),
    "dataset": (
        "labelled frames from the fleet server as a training dataset",
        "Datasets for `cropfollow train`: the frames people labelled in the tablet's clips.",
    ),
}
# The order of `cropfollow --help`: the domain, then each package up the layers, then the top.
PACKAGES = (cropfollow.cli, sim.cli, training.cli, robot_agent.cli, app.cli, bench_cli)


class _Groups(Mapping[str, Subparsers]):
    """The shared groups' ACTION subparsers, made on first use."""

    def __init__(self, sub: Subparsers) -> None:
        self._sub = sub
        self._made: dict[str, Subparsers] = {}

    def __getitem__(self, name: str) -> Subparsers:
        if name not in self._made:
            if name not in SHARED_GROUPS:
                raise KeyError(f"{name!r} is not a shared command group; add it to SHARED_GROUPS")
            help_text, description = SHARED_GROUPS[name]
            group = self._sub.add_parser(name, help=help_text, description=description)
            self._made[name] = group.add_subparsers(
                dest=f"{name}_command", metavar="ACTION", required=True
            )
        return self._made[name]

    def __iter__(self) -> Iterator[str]:
        return iter(SHARED_GROUPS)

    def __len__(self) -> int:
        return len(SHARED_GROUPS)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cropfollow",
        description=(
            "CropFollow: visual row following for under-canopy farm robots. "
            "Run `cropfollow COMMAND --help` for each command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    groups = _Groups(sub)
    for package in PACKAGES:
        package.register(sub, groups)
    _register_fleet_demo(groups["sim"])
    _register_flywheel_demo(groups["sim"])
    return parser


def _register_fleet_demo(sim_sub: Subparsers) -> None:
    p = sim_sub.add_parser(
        "fleet-demo",
        help="the whole system: a fleet server, simulated robots, runs, metrics",
        description=(
            "Start a fleet server process on OUT/fleet.db, connect ROBOTS simulated robots, "
            "start RUNS rows on each through the HTTP API (alternating early and late season), "
            "and print the server's metres per intervention by robot, growth stage and model "
            "version (also OUT/fleet-metrics.json). With --serve: the fleet and the tablet app "
            "for people to try, with demo logins, until Ctrl-C."
        ),
    )
    p.add_argument("--out", type=Path, metavar="DIR", help="default out/fleet-serve with --serve")
    p.add_argument("--robots", type=int, help="default 2 (3 with --serve)")
    p.add_argument("--runs", type=int, default=2, help="rows per robot (default 2)")
    p.add_argument("--row-length", type=float, help="metres per row (default 30; 40 with --serve)")
    p.add_argument(
        "--perception",
        choices=("noise", "model"),
        default="noise",
        help="noise (default) or model (renders frames and runs the shipped model)",
    )
    p.add_argument(
        "--serve",
        action="store_true",
        help="keep serving: the app at the printed URL, robots driving rows on their own",
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="--serve: listen here (0.0.0.0: the farm LAN)"
    )
    p.add_argument("--port", type=int, default=8000, help="--serve: default 8000 (0: any free)")
    p.add_argument(
        "--no-help-requests",
        action="store_true",
        help="--serve: at an intervention a robot resets itself instead of asking for help",
    )
    p.add_argument(
        "--screenshots",
        type=Path,
        metavar="DIR",
        help="--serve: take the main screens' screenshots into DIR (headless Chromium), then end",
    )
    p.add_argument(
        "--rollout",
        type=Path,
        metavar="MODEL.cfpkg",
        help=(
            "after the rows, roll this model out through the API (the first robot as the canary, "
            "then the rest) while the robots drive on, then RUNS more rows each; the robots "
            "steer with the model and run the model updater (needs --rollout-key)"
        ),
    )
    p.add_argument(
        "--rollout-key",
        type=Path,
        metavar="NAME.pub",
        help="the public key that signed --rollout's package (the server and robots trust it)",
    )
    p.set_defaults(handler=_cmd_sim_fleet_demo)


def _register_flywheel_demo(sim_sub: Subparsers) -> None:
    p = sim_sub.add_parser(
        "flywheel-demo",
        help="the data flywheel: clips → labels → dataset → fine-tune → canary → metrics",
        description=(
            "A fleet server and ROBOTS simulated robots on the shipped model drive hard rows and "
            "keep clips; the clips' frames are labelled through the labelling API from the "
            "simulator's ground truth (standing in for a person); the labelled frames are "
            "exported, the shipped network recovered and fine-tuned on them on CPU, evaluated "
            "against the shipped model on held-out field runs, signed and rolled out to a "
            "canary; every robot drives on, and the server's metres per intervention by model "
            "version are printed (OUT/flywheel.json)."
        ),
    )
    # defaults: cropfollow_tools.flywheel_demo.FlywheelOptions (not imported here: --help
    # must not wait for the simulator)
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--robots", type=int, help="default 2")
    p.add_argument("--rows-before", type=int, help="rows per robot before the rollout (default 3)")
    p.add_argument("--rows-after", type=int, help="rows per robot after it (default 2)")
    p.add_argument("--row-length", type=float, help="metres per row (default 40)")
    p.add_argument("--epochs", type=int, help="fine-tuning epochs (default 2)")
    p.set_defaults(handler=_cmd_sim_flywheel_demo)


def _cmd_sim_flywheel_demo(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from cropfollow_tools.flywheel_demo import FlywheelOptions, flywheel_demo

    given = {
        "robots": args.robots,
        "rows_before": args.rows_before,
        "rows_after": args.rows_after,
        "row_length_m": args.row_length,
        "epochs": args.epochs,
    }
    options = replace(FlywheelOptions(), **{k: v for k, v in given.items() if v is not None})
    flywheel_demo(args.out, options, log=lambda m: print(m, flush=True))
    return 0


def _cmd_sim_fleet_demo(args: argparse.Namespace) -> int:
    from cropfollow_tools import fleet_demo

    def log(m: str) -> None:
        print(m, flush=True)

    if args.serve:
        options = fleet_demo.ServeOptions(
            robots=args.robots or fleet_demo.SERVE_ROBOTS,
            row_length_m=args.row_length or fleet_demo.SERVE_ROW_LENGTH_M,
            perception=args.perception,
            host=args.host,
            port=args.port,
            ask_for_help=not args.no_help_requests,
        )
        out = args.out or Path("out/fleet-serve")
        if args.screenshots:
            from cropfollow_tools.ui_screenshots import screenshots_of_demo

            screenshots_of_demo(out, options, args.screenshots, log)
        else:
            fleet_demo.serve_demo(out, options, log)
        return 0
    if args.screenshots:
        raise ValueError("--screenshots needs --serve (it photographs the served app)")
    if args.out is None:
        raise ValueError("give the folder for the demo's database and metrics with --out DIR")
    rollout = None
    if args.rollout or args.rollout_key:
        if not (args.rollout and args.rollout_key):
            raise ValueError("--rollout and --rollout-key go together: the package and its signer")
        from cropfollow_tools.demo_rollout import DemoRollout

        rollout = DemoRollout(args.rollout, args.rollout_key)
    fleet_demo.fleet_demo(
        args.out,
        args.robots or 2,
        args.runs,
        args.row_length or 30.0,
        args.perception,
        rollout=rollout,
        log=log,
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    from cropfollow_tools.child_processes import die_with_parent_from_env, sigterm_as_interrupt

    try:
        die_with_parent_from_env(os.environ)  # a LocalServer child ends with its parent
        # SIGTERM (a timeout, a job runner) unwinds like Ctrl-C, so the commands that start
        # servers and robot processes stop them in their `finally` blocks
        with sigterm_as_interrupt():
            return handler(args)
    except KeyboardInterrupt:
        print(f"cropfollow {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:
        # CameraError and AnnotationError are ValueErrors with messages written for people.
        print(f"cropfollow {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
