"""`cropfollow sim …`: scenarios, contact sheets, datasets, closed-loop runs and tables, and
a simulated robot for a fleet server.

argparse only at import time; each handler imports what it runs (the renderer, the agent).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from cropfollow.cli import Groups, Subparsers


def register(sub: Subparsers, groups: Groups) -> None:
    sim_sub = groups["sim"]
    p = sim_sub.add_parser(
        "scenarios",
        help="list the shipped scenarios and suites",
        description="List the shipped scenarios (with their descriptions) and the suites.",
    )
    p.set_defaults(handler=_cmd_sim_scenarios)
    p = sim_sub.add_parser(
        "schema",
        help="print the scenario file schema (markdown)",
        description="Print every scenario key with its default, range, unit and meaning.",
    )
    p.set_defaults(handler=_cmd_sim_schema)
    p = sim_sub.add_parser(
        "preview",
        help="render a contact sheet of scenarios across poses",
        description=(
            "Render each scenario from six poses (centred, off to each side, turned each way) "
            "into one captioned PNG. Give --scenario (repeatable; a name or a TOML file) or "
            "--suite; the default is the standard suite."
        ),
    )
    p.add_argument(
        "--scenario", action="append", metavar="NAME|FILE", help="a scenario (repeatable)"
    )
    p.add_argument("--suite", metavar="NAME", help="a suite of scenarios (default: standard)")
    p.add_argument("--out", type=Path, required=True, metavar="sheet.png")
    p.add_argument(
        "--look",
        choices=("classic", "field"),
        default=None,
        help="draw every scenario in this renderer look (default: each scenario's render.look)",
    )
    p.set_defaults(handler=_cmd_sim_preview)
    p = sim_sub.add_parser(
        "dataset",
        help="drive zig-zag runs and write labelled frames",
        description=(
            "Write COUNT labelled frames to a new folder OUT: images/, labels.csv (image, "
            "heading_deg, distance_ratio, run, crop, growth_stage, ...) and annotations.jsonl. "
            "Each run drives one freshly generated field of a scenario with zig-zag manoeuvres; "
            "split training and validation by run. Uses every core; the same seed gives the "
            "same data."
        ),
    )
    p.add_argument(
        "--suite",
        default=None,
        metavar="NAME",
        help="scenarios to cycle through (default: standard)",
    )
    p.add_argument(
        "--scenario", action="append", metavar="NAME|FILE", help="instead of a suite (repeatable)"
    )
    p.add_argument("--count", type=int, required=True, help="frames to write")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="a new or empty folder")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--frames-per-run", type=int, default=200, help="frames per run (default 200)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    p.add_argument(
        "--format", choices=("jpg", "png"), default="jpg", help="image format (default jpg)"
    )
    p.add_argument(
        "--randomise-camera",
        action="store_true",
        help=(
            "draw each run's camera mount (pitch -5..15 deg down, roll +-5 deg, height "
            "0.2-0.6 m), horizontal field of view (80-115 deg), image size (real sensor "
            "modes) and barrel lens distortion from the seed, and add camera_* columns to "
            "labels.csv (default: the scenario's mount, default camera)"
        ),
    )
    p.add_argument(
        "--randomise-robot",
        action="store_true",
        help=(
            "draw each run's robot size (track 0.20-0.45 m; footprint and the camera's place "
            "on the body scaled from TerraSentia's; a wider robot weaves less) and add robot_* "
            "columns to labels.csv (default: the scenario's robot)"
        ),
    )
    p.set_defaults(handler=_cmd_sim_dataset)

    p = sim_sub.add_parser(
        "run",
        help="drive rows in closed loop and count interventions",
        description=(
            "Drive DISTANCE metres of a scenario's rows with the real agent (EKF, MPC, PID, "
            "safety) in lock-step with the simulator, and report distance, interventions (by "
            "cause), metres per intervention with a 95%% Poisson interval, cross-track and "
            "heading RMSE and control step latency; write a trajectory plot next to --json. "
            "--perception model runs the shipped ONNX model on rendered frames; noise uses an "
            "error model fitted to the model's evaluation report (fast)."
        ),
    )
    p.add_argument("--scenario", required=True, metavar="NAME|FILE")
    p.add_argument("--system", choices=("cropfollow", "lidar", "oracle"), default="cropfollow")
    p.add_argument("--no-imu", action="store_true", help="the paper's w/o IMU variant")
    p.add_argument("--fps", type=float, help="camera frame rate (default: the scenario's)")
    p.add_argument(
        "--speed",
        type=float,
        help="cruise speed m/s, at most the body's top speed (sim/robot.py MAX_SPEED_MPS; default: the scenario's)",
    )
    p.add_argument("--distance", type=float, default=100.0, metavar="M", help="default 100")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--perception", choices=("noise", "model"), default="noise")
    p.add_argument("--model", type=Path, metavar="PACKAGE", help="default: the shipped model")
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.add_argument(
        "--metrics", type=Path, metavar="metrics.json", help="error model source (noise mode)"
    )
    p.add_argument("--json", type=Path, metavar="OUT.json", help="write the metrics here")
    p.add_argument("--log", type=Path, metavar="RUN.mcap", help="record the run (MCAP)")
    reference = p.add_mutually_exclusive_group()
    reference.add_argument(
        "--straight-reference",
        action="store_true",
        help="the paper's straight reference line (the default with --perception model: the "
        "network's heading already leans into a bend)",
    )
    reference.add_argument(
        "--curved-reference",
        action="store_true",
        help="a reference that bends with the row's estimated curvature (the default with the "
        "error model, the oracle and LiDAR)",
    )
    p.set_defaults(handler=_cmd_sim_run)
    p = sim_sub.add_parser(
        "eval",
        help="the paper's closed-loop tables in simulation",
        description=(
            "Paired-seed closed-loop runs across systems, IMU, frame rates (22/10/5/2.3 FPS), "
            "speeds (0.6/1.0/1.4 m/s) and gap crossing; writes REPORT/report.md, metrics.json "
            "and trajectory plots."
        ),
    )
    p.add_argument("--suite", default="standard", metavar="NAME")
    p.add_argument("--scenario", action="append", metavar="NAME|FILE", help="instead of a suite")
    p.add_argument("--report", type=Path, required=True, metavar="DIR")
    p.add_argument("--seeds", type=int, default=2, help="paired seeds per cell (default 2)")
    p.add_argument(
        "--first-seed",
        type=int,
        default=0,
        metavar="N",
        help="seeds N, N+1, ... (default 0): more fields for an earlier report's cells",
    )
    p.add_argument(
        "--distance", type=float, default=100.0, metavar="M", help="per run (default 100)"
    )
    p.add_argument("--perception", choices=("noise", "model"), default="noise")
    p.add_argument(
        "--metrics", type=Path, metavar="metrics.json", help="error model source (noise mode)"
    )
    p.add_argument("--model", type=Path, metavar="PACKAGE", help="network (model mode)")
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.add_argument(
        "--studies",
        default="systems,fps,speed,gaps",
        help="comma-separated subset of systems,fps,speed,gaps (default: all), or headline: "
        "CropFollow with IMU alone, a row a scenario",
    )
    p.add_argument(
        "--target",
        type=float,
        metavar="M",
        help="metres per intervention the headline is judged against (default: the product's "
        "2,000 m, sim/evaluation.py)",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="local processes the runs spread over (default: every core; 1: one by one here)",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run on a Ray cluster instead: auto, local, host:port or ray://host:port "
        "(pip install 'cropfollow[ray]'); the report is the local run's",
    )
    p.set_defaults(handler=_cmd_sim_eval)

    p = sim_sub.add_parser(
        "fit-errors",
        help="fit the conditional error model: the network's errors per crop, stage, condition",
        description=(
            "An oracle drives each scenario while every frame it reads is rendered and given to "
            "the network; its errors against the truth are fitted per crop, growth stage and "
            "frame condition (a gap in a lane row in view, a weedy lane, clear): bias, median "
            "and p95, and the σ the network reported. The file is a --metrics file for sim "
            "run and sim eval (noise perception)."
        ),
    )
    p.add_argument("--suite", default="standard", metavar="NAME")
    p.add_argument("--scenario", action="append", metavar="NAME|FILE", help="instead of a suite")
    p.add_argument(
        "--seeds",
        default="100,101",
        help="comma-separated seeds (default 100,101: fields apart from sim eval's 0, 1, ...)",
    )
    p.add_argument("--distance", type=float, default=40.0, metavar="M", help="per run (default 40)")
    p.add_argument("--fps", type=float, default=20.0, help="frame rate (default 20)")
    p.add_argument("--model", type=Path, metavar="PACKAGE", help="default: the shipped model")
    p.add_argument("--key", type=Path, action="append", metavar="NAME.pub")
    p.add_argument("--out", type=Path, required=True, metavar="ERRORS.json")
    p.set_defaults(handler=_cmd_sim_fit_errors)

    p = sim_sub.add_parser(
        "robot",
        help="a simulated robot that connects to a fleet server and drives the runs it is given",
        description=(
            "Connect to the fleet server as robot ID (key from --key-file or CROPFOLLOW_ROBOT_KEY), "
            "report status, and drive each run an agronomist starts (POST /api/v1/robots/ID/runs) "
            "in the simulator with the real agent: telemetry, interventions and the run's end go "
            "to the server through a durable outbox; pause, resume, stop and e-stop are obeyed. "
            "The row is the shipped scenario of the run's growth stage (early-straight, "
            "late-curved)."
        ),
    )
    p.add_argument("--server", required=True, metavar="URL", help="e.g. http://127.0.0.1:8000")
    p.add_argument("--robot-id", type=int, required=True)
    p.add_argument("--key-file", type=Path, help="file holding the robot's key")
    p.add_argument("--outbox", type=Path, default=Path("outbox.db"), help="default outbox.db")
    p.add_argument(
        "--perception",
        choices=("noise", "model"),
        default="noise",
        help="noise (default): the model's fitted error model; model: render and run it",
    )
    p.add_argument("--model", type=Path, help="model package (default: the shipped one)")
    p.add_argument("--key", type=Path, action="append", help="trusted public key (repeatable)")
    p.add_argument("--row-length", type=float, default=50.0, help="metres per row (default 50)")
    p.add_argument("--runs", type=int, help="exit after this many runs (default: serve until ^C)")
    p.add_argument(
        "--ask-for-help",
        action="store_true",
        help="at an intervention, stop and ask the fleet for help (answered from the tablet: "
        "resume, skip the row, stop) instead of being reset at once",
    )
    p.add_argument(
        "--updater",
        type=Path,
        metavar="DIR",
        help="run the model updater (over-the-air deploys from the server's rollouts) with "
        "its models in DIR; needs --perception model",
    )
    p.add_argument(
        "--pace",
        type=float,
        default=1.0,
        metavar="X",
        help="simulated seconds per wall second (default 1: a row takes as long as on a "
        "robot; 10: ten times faster; 0: as fast as the CPU allows)",
    )
    p.set_defaults(handler=_cmd_sim_robot)


def _scenarios(names: list[str] | None, suite_name: str | None):  # type: ignore[no-untyped-def]
    from sim.scenario import load_scenario, suite

    if names and suite_name:
        raise ValueError("give --scenario or --suite, not both")
    if names:
        return [load_scenario(n) for n in names]
    return suite(suite_name or "standard")


def _cmd_sim_scenarios(args: argparse.Namespace) -> int:
    import tomllib
    from importlib import resources

    from sim.scenario import load_scenario, scenario_names

    for name in scenario_names():
        print(f"{name:22} {load_scenario(name).description}")
    suites = tomllib.loads(
        (resources.files("sim") / "scenarios" / "suites.toml").read_text(encoding="utf-8")
    )
    for name, body in suites.items():
        print(f"suite {name}: {', '.join(body['scenarios'])}")
    return 0


def _cmd_sim_schema(args: argparse.Namespace) -> int:
    from sim.scenario import schema_markdown

    sys.stdout.write(schema_markdown())
    return 0


def _cmd_sim_preview(args: argparse.Namespace) -> int:
    import cv2

    from sim.preview import contact_sheet

    sheet = contact_sheet(_scenarios(args.scenario, args.suite), look=args.look)
    if not cv2.imwrite(str(args.out), sheet):
        raise OSError(f"could not write {args.out}")
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})", file=sys.stderr)
    return 0


def _cmd_sim_dataset(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from sim.dataset import write_dataset

    scenarios = _scenarios(args.scenario, args.suite)
    start = time.perf_counter()
    with tqdm(total=args.count, unit="img", disable=None, file=sys.stderr) as bar:
        written = write_dataset(
            scenarios,
            args.count,
            args.out,
            args.seed,
            workers=args.workers,
            frames_per_run=args.frames_per_run,
            image_format=args.format,
            randomise_camera=args.randomise_camera,
            randomise_robot=args.randomise_robot,
            progress=bar.update,
        )
    elapsed = time.perf_counter() - start
    print(
        f"wrote {written} frames to {args.out} in {elapsed:.1f} s ({written / elapsed:.0f} frames/s)",
        file=sys.stderr,
    )
    return 0


def _cmd_sim_run(args: argparse.Namespace) -> int:
    from sim.closed_loop import (
        DEFAULT_KEY,
        DEFAULT_METRICS,
        DEFAULT_MODEL,
        LoopSpec,
        run_loop,
        trajectory_plot,
        write_json,
    )
    from sim.scenario import load_scenario

    spec = LoopSpec(
        load_scenario(args.scenario),
        system=args.system,
        use_imu=not args.no_imu,
        fps=args.fps,
        speed_mps=args.speed,
        distance_m=args.distance,
        seed=args.seed,
        perception=args.perception,
        model_path=args.model or DEFAULT_MODEL,
        key_paths=tuple(args.key or [DEFAULT_KEY]),
        metrics_path=args.metrics or DEFAULT_METRICS,
        log_path=args.log,
        follow_curvature=(
            False if args.straight_reference else True if args.curved_reference else None
        ),
    )
    result = run_loop(spec)
    m = result.metrics
    lo, hi = m["m_per_intervention_95"]
    pushed = f", pushed {m['pushed_m']:.1f} m by people" if m["pushed_m"] > 0 else ""
    print(
        f"{m['scenario']} / {m['system']}{'' if m['imu'] else ' w/o IMU'} / {m['perception']}, "
        f"{m['fps']:g} FPS, {m['speed_mps']:g} m/s commanded (drove "
        f"{m['driven_speed_mps']:.2f} m/s), seed {m['seed']}: {m['distance_m']:.1f} m driven"
        f"{pushed}{'' if m['completed'] else ' (gave up: time limit)'}"
    )
    causes = ", ".join(f"{k} {v}" for k, v in m["interventions_by_cause"].items()) or "none"
    per = (
        f"m per intervention {m['m_per_intervention']:.0f} (95%: {lo:.0f}–{hi:.0f})"
        if m["could_run"]
        else "could not run"
    )
    print(f"interventions: {m['interventions']} ({causes}); {per}")
    obstacles = lane_obstacle_summary(m)
    if obstacles:
        print(obstacles)
    track = (
        f"cross-track RMSE {m['cross_track_rmse_m'] * 100:.1f} cm, p95 "
        f"{m['cross_track_p95_m'] * 100:.1f} cm; heading RMSE {m['heading_rmse_deg']:.2f}°"
        if m["could_run"]
        else "could not run: people moved it further than it drove, so no RMSE"
    )
    print(
        f"{track}; control step p50 {m['control_p50_ms']:.2f} ms, p99 "
        f"{m['control_p99_ms']:.2f} ms; {m['realtime_factor']:.1f}x real time"
    )
    if result.updates:
        print(perception_summary(result.updates, result.coasts))
    if m["could_run"] and m["corner_cut_m"] == m["corner_cut_m"]:  # NaN: no bends
        reference = "reference follows the row" if spec.curved_reference else "straight reference"
        side = "inside" if m["corner_cut_m"] >= 0 else "outside"
        print(
            f"on bends of 20 m radius or less ({reference}): {abs(m['corner_cut_m']) * 100:.1f} cm "
            f"{side} the lane centre on average"
        )
    if args.json:
        write_json(m, args.json)
        trajectory_plot(result, args.json.with_suffix(".png"))
        print(f"wrote {args.json} and {args.json.with_suffix('.png')}")
    return 0


def lane_obstacle_summary(m: dict[str, Any]) -> str:
    """The run's lane obstacles in words (empty without any): how many it covered, how many
    block every line its body can take (sim.passability) and how many interventions were
    at those, with what is left of the rate without them."""
    from cropfollow.stats import per_intervention

    lane = m.get("lane_obstacles") or {}
    if not lane.get("total"):
        return ""
    blocked = m.get("blocked_interventions", 0)
    rest = m["interventions"] - blocked
    per = per_intervention(m["distance_m"], rest)
    lo, hi = per.interval_or_inf_m()
    return (
        f"lane obstacles: {lane['total']} covered, {lane['blocking']} blocking every line the "
        f"body can take (a person clears those for any robot); {blocked} of the "
        f"interventions were at them; without those, {rest}: m per intervention "
        f"{_fmt_inf(per.point_or_inf_m())} (95%: {_fmt_inf(lo)}–{_fmt_inf(hi)})"
    )


def _fmt_inf(v: float) -> str:
    return "∞" if v == float("inf") else f"{v:.0f}"


def perception_summary(updates: dict[str, int], coasts: list[dict[str, object]]) -> str:
    """What the estimator made of the run's perception results, in words: how many it fused
    (and of them, from one row alone), how many it did not because a row was not seen (or
    was unsure), and the coasts (robot_agent.agent)."""
    from robot_agent.agent import ROW_ALONE, ROW_NOT_SEEN, ROW_UNSURE
    from robot_agent.estimator import ACCEPTED, GATED, INITIALISED, INVALID, RESET, TOO_OLD

    alone = updates.get(ROW_ALONE, 0)
    fused = sum(updates.get(k, 0) for k in (ACCEPTED, INITIALISED, RESET))
    parts = [f"{fused} fused" + (f" ({alone} from one row alone)" if alone else "")]
    for key, words in (
        (ROW_NOT_SEEN, "not fused: a row not seen"),
        (ROW_UNSURE, "not fused: unsure under the canopy"),
        (GATED, "gated"),
        (TOO_OLD, "too old"),
        (INVALID, "invalid"),
    ):
        if updates.get(key):
            parts.append(f"{updates[key]} {words}")
    text = "perception results: " + ", ".join(parts)
    if coasts:
        line = sum(1 for c in coasts if c.get("from_line"))
        text += f"; {len(coasts)} coast(s) on odometry and the gyro ({line} from the lane line)"
    return text


def _cmd_sim_fit_errors(args: argparse.Namespace) -> int:
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL
    from sim.error_fit import collect, fit, write
    from sim.scenario import load_scenario, suite

    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        print(f"--seeds must be comma-separated whole numbers, got {args.seeds!r}", file=sys.stderr)
        return 2
    if not seeds or not args.distance > 0:
        print("--seeds needs at least one seed and --distance a positive length", file=sys.stderr)
        return 2
    scenarios = [load_scenario(s) for s in args.scenario] if args.scenario else suite(args.suite)
    model = args.model or DEFAULT_MODEL
    errors = collect(
        scenarios,
        seeds,
        args.distance,
        model,
        tuple(args.key or [DEFAULT_KEY]),
        args.fps,
        progress=lambda m: print(m, flush=True),
    )
    content = fit(errors, Path(model).name, [s.name for s in scenarios])
    write(content, args.out)
    for b in content["conditional"]["bins"]:
        h, d = b["heading_deg"], b["distance_ratio"]
        print(
            f"{b['crop']} {b['growth_stage']} {b['condition']}: {b['frames']} frames, heading "
            f"bias {h['bias']:+.2f}° median {h['median']:.2f}° p95 {h['p95']:.2f}° σ "
            f"{h['sigma_core'] or float('nan'):.2f}/{h['sigma_wide'] or float('nan'):.2f}°; d bias "
            f"{d['bias']:+.3f} median {d['median']:.3f} p95 {d['p95']:.3f} σ "
            f"{d['sigma_core'] or float('nan'):.3f}/{d['sigma_wide'] or float('nan'):.3f}"
        )
    print(f"wrote {args.out} ({len(errors)} frames)")
    return 0


def _cmd_sim_eval(args: argparse.Namespace) -> int:
    from sim.evaluation import EvalConfig, run_eval
    from sim.scenario import load_scenario, suite

    scenarios = [load_scenario(s) for s in args.scenario] if args.scenario else suite(args.suite)
    studies = tuple(s.strip() for s in args.studies.split(",") if s.strip())
    unknown = set(studies) - {"headline", "systems", "fps", "speed", "gaps"}
    if unknown:
        raise ValueError(
            f"unknown --studies {sorted(unknown)}; choose from headline,systems,fps,speed,gaps"
        )
    if args.target is not None and not args.target > 0:
        raise ValueError(f"--target must be a positive distance in metres, got {args.target:g}")
    if args.seeds < 1:
        raise ValueError("--seeds must be at least 1")
    if args.first_seed < 0:
        raise ValueError(f"--first-seed must be 0 or more, got {args.first_seed}")
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL

    config = EvalConfig(
        tuple(scenarios),
        seeds=tuple(range(args.first_seed, args.first_seed + args.seeds)),
        distance_m=args.distance,
        perception=args.perception,
        studies=studies,
        metrics_path=args.metrics or DEFAULT_METRICS,
        model_path=args.model or DEFAULT_MODEL,
        key_paths=tuple(args.key or [DEFAULT_KEY]),
        workers=args.workers,
        ray_address=args.ray,
        **({} if args.target is None else {"target_m": args.target}),
    )
    run_eval(config, args.report, progress=lambda line: print(line, file=sys.stderr, flush=True))
    print((args.report / "report.md").read_text())
    return 0


def _cmd_sim_robot(args: argparse.Namespace) -> int:
    import os

    from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL
    from sim.fleet_robot import SimRobotSpec, serve

    key = (
        args.key_file.read_text().strip()
        if args.key_file
        else os.environ.get("CROPFOLLOW_ROBOT_KEY")
    )
    if not key:
        raise ValueError("give the robot's key with --key-file or CROPFOLLOW_ROBOT_KEY")
    if not args.pace >= 0.0:
        raise ValueError(
            f"--pace must be 0 (as fast as it runs) or a positive speed-up, got {args.pace:g}"
        )
    spec = SimRobotSpec(
        server=args.server,
        robot_id=args.robot_id,
        key=key,
        outbox=args.outbox,
        perception=args.perception,
        model_path=args.model or DEFAULT_MODEL,
        key_paths=tuple(args.key or [DEFAULT_KEY]),
        row_length_m=args.row_length,
        runs=args.runs,
        ask_for_help=args.ask_for_help,
        updater_dir=args.updater,
        pace=args.pace or None,
    )
    try:
        runs = serve(spec, log=lambda m: print(m, flush=True))
    except KeyboardInterrupt:
        return 0
    except PermissionError as exc:
        raise ValueError(str(exc)) from exc
    print(f"served {runs} run(s)")
    return 0
