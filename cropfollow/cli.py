"""The ``cropfollow`` command. Each subcommand imports what it needs when it runs."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TextIO

Handler = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cropfollow",
        description=(
            "CropFollow: visual row following for under-canopy farm robots. "
            "Run `cropfollow COMMAND --help` for each command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "label",
        help="turn annotated lines (JSONL) into heading/ratio labels (CSV)",
        description=(
            "Ground-truth annotated frames: each line of ANNOTATIONS.jsonl is one annotation "
            "(horizon or stalks, left and right row lines, in pixels). Writes "
            "image,heading_deg,distance_ratio,roll_deg,pitch_deg per good line. A bad line is "
            "reported on stderr with its line number and the good lines are still written; "
            "the exit status is 1 when any line failed."
        ),
    )
    p.add_argument("annotations", type=Path, metavar="ANNOTATIONS.jsonl")
    p.add_argument(
        "--camera",
        type=Path,
        required=True,
        metavar="CAMERA.json",
        help="intrinsics of the annotated images (see `cropfollow camera default`)",
    )
    p.add_argument("--out", type=Path, metavar="labels.csv", help="output CSV (default: stdout)")
    p.set_defaults(handler=_cmd_label)

    cam = sub.add_parser(
        "camera",
        help="camera intrinsics files",
        description="Write or inspect the pinhole intrinsics (JSON) that labelling uses.",
    )
    cam_sub = cam.add_subparsers(dest="camera_command", metavar="ACTION", required=True)
    p = cam_sub.add_parser(
        "default",
        help="write the default 320x240 camera (TerraSentia OV2710, resized)",
        description=(
            "Write the camera of the frames the perception model sees: TerraSentia's OV2710 "
            "calibration at 832x468 (fx = 342.69, cx = 407.9, cy = 221.8) resized to "
            "WIDTHxHEIGHT (default 320x240)."
        ),
    )
    p.add_argument("--size", default="320x240", metavar="WxH", help="image size (default 320x240)")
    p.add_argument("--out", type=Path, metavar="CAMERA.json", help="output file (default: stdout)")
    p.set_defaults(handler=_cmd_camera_default)
    p = cam_sub.add_parser(
        "show",
        help="check a camera file and print its field of view",
        description="Validate CAMERA.json and print its intrinsics and field of view.",
    )
    p.add_argument("camera", type=Path, metavar="CAMERA.json")
    p.set_defaults(handler=_cmd_camera_show)

    gt = sub.add_parser(
        "gt",
        help="synthetic annotations and the ground-truthing round-trip check",
        description=(
            "Synthetic annotations drawn from known poses by the forward model, for testing "
            "annotation pipelines and measuring how annotation noise turns into label error."
        ),
    )
    gt_sub = gt.add_subparsers(dest="gt_command", metavar="ACTION", required=True)
    p = gt_sub.add_parser(
        "synth",
        help="write synthetic annotations (JSONL) and their true poses (CSV)",
        description=(
            "Draw COUNT random poses (roll ±10°, pitch 0–30°, heading ±35°, d 0.1–0.9, lane "
            "0.5–1.0 m, height 0.2–0.6 m), alternating horizon and stalk annotations, jitter "
            "every endpoint by Gaussian noise, and write them with their truth."
        ),
    )
    _study_args(p)
    p.add_argument("--out", type=Path, required=True, metavar="ANNOTATIONS.jsonl")
    p.add_argument("--truth", type=Path, metavar="truth.csv", help="write the true poses here")
    p.set_defaults(handler=_cmd_gt_synth)
    p = gt_sub.add_parser(
        "check",
        help="label synthetic annotations and print the error distribution",
        description=(
            "Round trip: synthetic annotations → labels → absolute error against the true "
            "pose, for horizon and stalk annotations; prints median, 95th percentile and max."
        ),
    )
    _study_args(p)
    p.add_argument(
        "--stalk-horizon",
        choices=("through-vanishing-point", "paper"),
        default="through-vanishing-point",
        help="stalk mode: fit the horizon through the rows' vanishing point (default), or "
        "from the stalks alone as the paper does",
    )
    p.set_defaults(handler=_cmd_gt_check)
    p = gt_sub.add_parser(
        "figure",
        help="draw the four ground-truthing steps of one annotation as a PNG",
        description=(
            "Draw an annotation as annotated, then after roll, pitch and heading correction "
            "(horizon yellow, left row red, right row blue, stalks green, principal point "
            "white). Without --annotation, a synthetic one is drawn from a random pose."
        ),
    )
    p.add_argument(
        "--annotation",
        type=Path,
        metavar="ANNOTATION.json",
        help="one annotation (a JSON object, or the first line of a JSONL file)",
    )
    p.add_argument("--camera", type=Path, metavar="CAMERA.json", help="default: the default camera")
    p.add_argument("--seed", type=int, default=3, help="seed of the synthetic pose (default 3)")
    p.add_argument("--out", type=Path, required=True, metavar="FIGURE.png")
    p.set_defaults(handler=_cmd_gt_figure)

    simp = sub.add_parser(
        "sim",
        help="the simulator: scenarios, contact sheets, datasets",
        description="The simulated field: scenario files, contact sheets and training data.",
    )
    sim_sub = simp.add_subparsers(dest="sim_command", metavar="ACTION", required=True)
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
    p.add_argument("--speed", type=float, help="cruise speed m/s (default: the scenario's)")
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
        help="comma-separated subset of systems,fps,speed,gaps (default: all)",
    )
    p.set_defaults(handler=_cmd_sim_eval)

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
    p.set_defaults(handler=_cmd_sim_robot)

    p = sim_sub.add_parser(
        "fleet-demo",
        help="the whole system: a fleet server, simulated robots, runs, metrics",
        description=(
            "Start a fleet server process on OUT/fleet.db, connect ROBOTS simulated robots, "
            "start RUNS rows on each through the HTTP API (alternating early and late season), "
            "and print the server's metres per intervention by robot, growth stage and model "
            "version (also OUT/fleet-metrics.json)."
        ),
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--robots", type=int, default=2, help="default 2")
    p.add_argument("--runs", type=int, default=2, help="rows per robot (default 2)")
    p.add_argument("--row-length", type=float, default=30.0, help="metres per row (default 30)")
    p.add_argument(
        "--perception",
        choices=("noise", "model"),
        default="noise",
        help="noise (default) or model (renders frames and runs the shipped model)",
    )
    p.set_defaults(handler=_cmd_sim_fleet_demo)

    agent = sub.add_parser(
        "agent",
        help="the onboard agent: replay recorded runs",
        description="Tools for the onboard agent's run logs.",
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

    p = sub.add_parser(
        "merge-datasets",
        help="one training folder from several, keeping the first one's validation runs",
        description=(
            "Write OUT/labels.csv listing the frames of BASE and of each --add folder, with a "
            "split column: BASE's frames split as `cropfollow train --seed SEED` would split "
            "them, every added frame in training. A model trained on OUT is therefore scored on "
            "the same validation frames as one trained on BASE. Images are linked, not copied."
        ),
    )
    p.add_argument("base", type=Path, metavar="BASE")
    p.add_argument(
        "--add",
        type=Path,
        action="append",
        required=True,
        metavar="DIR",
        help="a dataset folder to add to training (repeatable)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="OUT")
    p.add_argument("--seed", type=int, default=0, help="the training seed whose split to keep")
    p.set_defaults(handler=_cmd_merge_datasets)

    p = sub.add_parser(
        "train",
        help="train the perception model on a labelled folder",
        description=(
            "Train the paper's ResNet-18 perception model on DATA (images + labels.csv), split "
            "by run 83/17. Defaults are the paper's recipe: L2 loss, Adam at 1e-4, ×0.1 at "
            "epochs 40 and 45 of 50 (scaled with --epochs). Writes RUN/checkpoint.pt (resumable), "
            "RUN/best.pt, RUN/history.jsonl. Runs under torchrun with DistributedDataParallel."
        ),
    )
    p.add_argument("--data", type=Path, required=True, metavar="DIR")
    p.add_argument("--out", type=Path, required=True, metavar="RUN")
    p.add_argument(
        "--model",
        choices=("separate", "combined"),
        default="separate",
        help="default: separate (the paper's best)",
    )
    p.add_argument("--epochs", type=int, default=50, help="default 50 (the paper)")
    p.add_argument("--batch-size", type=int, default=32, help="default 32")
    p.add_argument(
        "--lr", type=float, default=1e-4, help="Adam learning rate (default 1e-4, the paper)"
    )
    p.add_argument(
        "--init",
        type=Path,
        metavar="PATH",
        help="torchvision ResNet-18 ImageNet weights (resnet18-f37072fd.pth)",
    )
    p.add_argument("--seed", type=int, default=0, help="default 0")
    p.add_argument(
        "--input-size", default="320x240", metavar="WxH", help="network input (default 320x240)"
    )
    p.add_argument(
        "--sigma", action="store_true", help="also predict σ per output (Gaussian NLL loss)"
    )
    p.add_argument(
        "--max-images", type=int, help="train on a random subset of this many training frames"
    )
    p.add_argument(
        "--no-augment", action="store_true", help="turn the field-camera augmentations off"
    )
    p.add_argument(
        "--init-checkpoint",
        type=Path,
        metavar="CKPT",
        help="fine-tune: start from the weights of a CropFollow checkpoint of the same model",
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="auto (default): bf16 autocast where the CPU runs bf16 natively, else fp32",
    )
    p.add_argument("--resume", action="store_true", help="continue RUN from its checkpoint")
    p.set_defaults(handler=_cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="the paper's L1 table for a model against the median baseline",
        description=(
            "Evaluate a checkpoint or a model package on DATA: mean, median and p95 L1 error in "
            "heading and d for the median baseline and the model, by growth stage and crop, σ "
            "calibration, and plots; writes REPORT/report.md, metrics.json and PNGs."
        ),
    )
    p.add_argument("--model", type=Path, required=True, metavar="PACKAGE_OR_CHECKPOINT")
    p.add_argument("--data", type=Path, required=True, metavar="DIR")
    p.add_argument("--report", type=Path, required=True, metavar="DIR")
    p.add_argument(
        "--key", type=Path, action="append", metavar="NAME.pub", help="trusted key for a package"
    )
    p.add_argument(
        "--split",
        choices=("auto", "val", "all"),
        default="auto",
        help="auto: the model's validation runs when DATA holds them, else all frames",
    )
    p.set_defaults(handler=_cmd_evaluate)

    study = sub.add_parser(
        "study",
        help="the paper's studies: data efficiency, growth stage, crop transfer",
        description=(
            "Train and evaluate the models of one of the paper's studies on DATA and write "
            "OUT/table.md, OUT/study.json and OUT/study.png (models and reports in OUT/models). "
            "Models already trained in OUT are reused, so an interrupted study picks up again."
        ),
    )
    study_sub = study.add_subparsers(dest="study_command", metavar="STUDY", required=True)
    for name, text in (
        ("data-efficiency", "train on 100, 1000 and all images, thinned by frames and by runs"),
        ("growth-stage", "train on early, late and both; test on early and late"),
        ("crop-transfer", "corn → soybean: zero-shot, fine-tuned with k images, and from scratch"),
    ):
        p = study_sub.add_parser(name, help=text, description=f"Study: {text}.")
        p.add_argument("--data", type=Path, required=True, metavar="DIR")
        p.add_argument("--out", type=Path, required=True, metavar="DIR")
        p.add_argument("--model", choices=("separate", "combined"), default="separate")
        p.add_argument("--epochs", type=int, default=50)
        p.add_argument("--batch-size", type=int, default=32)
        p.add_argument("--lr", type=float, default=1e-4)
        p.add_argument("--input-size", default="320x240", metavar="WxH")
        p.add_argument("--sigma", action="store_true")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--init", type=Path, metavar="PATH", help="ImageNet ResNet-18 weights")
        if name == "data-efficiency":
            p.add_argument(
                "--sizes", default="100,1000,all", help="training-set sizes (default 100,1000,all)"
            )
        if name == "crop-transfer":
            p.add_argument(
                "--k", default="100,1000", help="soybean images for fine-tuning (default 100,1000)"
            )
        p.set_defaults(handler=_cmd_study, study=name)

    from app.cli import add_parsers as add_server_parsers  # argparse only: no server import yet

    add_server_parsers(sub)

    keys = sub.add_parser(
        "keys",
        help="model-signing keys",
        description="Ed25519 keys that sign model packages (the private key stays with the ML engineer).",
    )
    keys_sub = keys.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    p = keys_sub.add_parser(
        "generate",
        help="make a new Ed25519 signing key pair",
        description="Write DIR/NAME.key (private, owner-only) and DIR/NAME.pub. Never overwrites a key.",
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--name", default="signing", help="file stem (default: signing)")
    p.set_defaults(handler=_cmd_keys_generate)

    model = sub.add_parser(
        "model",
        help="export, pack, verify and inspect model packages",
        description="Model packages: one signed file with the ONNX network and its manifest.",
    )
    model_sub = model.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    p = model_sub.add_parser(
        "export",
        help="export a checkpoint to ONNX FP32 and INT8, with self-checks",
        description=(
            "Export CHECKPOINT to OUT/model.fp32.onnx and OUT/model.int8.onnx (static QDQ, "
            "per-channel, calibrated on training frames of DATA) and check: torch vs "
            "onnxruntime, and INT8 vs FP32 on validation frames (≤ 0.1° and ≤ 0.005 mean L1)."
        ),
    )
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument(
        "--data", type=Path, required=True, metavar="DIR", help="the training data folder"
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument(
        "--frames", type=int, default=300, help="validation frames for the checks (default 300)"
    )
    p.set_defaults(handler=_cmd_model_export)
    p = model_sub.add_parser(
        "pack",
        help="sign an export into one package file",
        description="Pack OUT of an export folder: the network, manifest.json and an Ed25519 signature.",
    )
    p.add_argument("--export", type=Path, required=True, metavar="DIR")
    p.add_argument("--key", type=Path, required=True, metavar="NAME.key")
    p.add_argument("--version", required=True, help="the package version, e.g. 2026.12.13-1")
    p.add_argument("--name", default="cropfollow-perception")
    p.add_argument("--precision", choices=("int8", "fp32"), default="int8")
    p.add_argument("--metrics", type=Path, help="evaluation metrics JSON to record in the manifest")
    p.add_argument("--out", type=Path, required=True, metavar="MODEL.cfpkg")
    p.set_defaults(handler=_cmd_model_pack)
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
    p.add_argument("--backend", choices=("osqp", "cvxpy"), default="osqp", help="default osqp")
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
    p.add_argument("--json", type=Path, metavar="OUT.json", help="also write the figures here")
    p.set_defaults(handler=_cmd_bench_ingest)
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
    return parser


def _study_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--count", type=int, default=500, help="annotations to draw (default 500)")
    p.add_argument(
        "--noise-px",
        type=float,
        default=1.0,
        help="std of Gaussian noise on each endpoint, pixels (default 1.0)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--camera",
        type=Path,
        metavar="CAMERA.json",
        help="camera to draw with (default: the 320x240 default camera)",
    )


def _load_camera(path: Path | None):  # type: ignore[no-untyped-def]
    from cropfollow.camera import Camera

    return Camera.default() if path is None else Camera.load(path)


def _cmd_label(args: argparse.Namespace) -> int:
    from cropfollow.labelling import label_lines

    camera = _load_camera(args.camera)
    with args.annotations.open(encoding="utf-8") as lines:
        source = str(args.annotations)
        if args.out is None:
            return _report_labels(label_lines(lines, source, camera, sys.stdout, sys.stderr))
        tmp = args.out.with_name(args.out.name + ".partial")
        try:
            with tmp.open("w", encoding="utf-8", newline="") as out:
                result = label_lines(lines, source, camera, out, sys.stderr)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    tmp.replace(args.out)  # never leave a half-written labels file under the real name
    return _report_labels(result)


def _report_labels(result: tuple[int, int]) -> int:
    good, bad = result
    print(f"labelled {good} of {good + bad} annotation(s); {bad} failed", file=sys.stderr)
    return 1 if bad else 0


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size must look like 320x240, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise SystemExit(f"--size must be positive, got {text!r}")
    return w, h


def _cmd_camera_default(args: argparse.Namespace) -> int:
    import json

    from cropfollow.camera import Camera

    w, h = _parse_size(args.size)
    camera = Camera.default().resized(w, h)
    text = json.dumps(camera.to_dict(), indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
    return 0


def _cmd_camera_show(args: argparse.Namespace) -> int:
    import math

    camera = _load_camera(args.camera)
    hfov = math.degrees(2 * math.atan((camera.width / 2) / camera.fx))
    vfov = math.degrees(2 * math.atan((camera.height / 2) / camera.fy))
    print(
        f"{camera.width}x{camera.height}  fx={camera.fx:.3f} fy={camera.fy:.3f} "
        f"cx={camera.cx:.3f} cy={camera.cy:.3f}  field of view {hfov:.1f}° x {vfov:.1f}°"
    )
    return 0


def _cmd_gt_synth(args: argparse.Namespace) -> int:
    import csv
    import json

    from cropfollow.annotation_synth import synthesize

    camera = _load_camera(args.camera)
    truth_file: TextIO | None = None
    writer = None
    if args.truth is not None:
        truth_file = args.truth.open("w", encoding="utf-8", newline="")
        writer = csv.writer(truth_file)
        writer.writerow(
            [
                "image",
                "mode",
                "heading_deg",
                "distance_ratio",
                "roll_deg",
                "pitch_deg",
                "lane_width_m",
                "camera_height_m",
            ]
        )
    try:
        with args.out.open("w", encoding="utf-8") as out:
            for truth, data in synthesize(camera, args.count, args.noise_px, args.seed):
                out.write(json.dumps(data) + "\n")
                if writer is not None:
                    writer.writerow(
                        [
                            truth.image,
                            truth.mode,
                            f"{truth.heading_deg:.6f}",
                            f"{truth.distance_ratio:.6f}",
                            f"{truth.roll_deg:.6f}",
                            f"{truth.pitch_deg:.6f}",
                            f"{truth.lane_width_m:.4f}",
                            f"{truth.camera_height_m:.4f}",
                        ]
                    )
    finally:
        if truth_file is not None:
            truth_file.close()
    print(f"wrote {args.count} annotation(s) to {args.out}", file=sys.stderr)
    return 0


def _cmd_gt_check(args: argparse.Namespace) -> int:
    from cropfollow.annotation_synth import roundtrip_study

    camera = _load_camera(args.camera)
    print(
        f"ground-truthing round trip: {args.count} annotations per mode, "
        f"endpoint noise {args.noise_px:g} px, seed {args.seed}, stalk horizon {args.stalk_horizon}, "
        f"camera {camera.width}x{camera.height} fx={camera.fx:.2f} fy={camera.fy:.2f}"
    )
    print("absolute error: median / p95 / max")
    print(
        f"{'mode':8} {'rejected':>8}  {'heading °':>24}  {'ratio d':>24}  {'roll °':>24}  {'pitch °':>24}"
    )
    for mode in ("horizon", "stalks"):
        r = roundtrip_study(camera, args.count, args.noise_px, args.seed, mode, args.stalk_horizon)
        cells = [
            f"{s.median:.4f} / {s.p95:.4f} / {s.max:.4f}"
            for s in (r.heading_deg, r.distance_ratio, r.roll_deg, r.pitch_deg)
        ]
        print(f"{mode:8} {r.rejected:>8}  " + "  ".join(f"{c:>24}" for c in cells))
    return 0


def _cmd_gt_figure(args: argparse.Namespace) -> int:
    import json

    from cropfollow.annotation_synth import synthesize
    from cropfollow.drawing import write_png
    from cropfollow.gt_figure import figure
    from cropfollow.rows import Annotation

    camera = _load_camera(args.camera)
    if args.annotation is not None:
        text = args.annotation.read_text(encoding="utf-8").strip()
        first = text.splitlines()[0] if text else ""
        try:
            data = json.loads(text if text.startswith("{") and "\n{" not in text else first)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{args.annotation} is not valid JSON: {exc}") from exc
    else:
        _, data = next(synthesize(camera, 1, 0.0, args.seed, modes=("horizon",)))
    write_png(args.out, figure(Annotation.from_dict(data), camera))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _cmd_bench_label(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from cropfollow.annotation_synth import synthesize
    from cropfollow.rows import label_from_annotation

    camera = _load_camera(None)
    data = [d for _, d in synthesize(camera, args.count, 1.0, 0)]
    per_us = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        for d in data:
            label_from_annotation(d, camera)
        per_us.append((time.perf_counter() - start) / len(data) * 1e6)
    v = np.asarray(per_us)
    print(
        f"bench label: {len(data)} annotations x {args.repeats} repeats; per annotation "
        f"median {np.median(v):.1f} µs (min {v.min():.1f}, max {v.max():.1f}); "
        f"{1e6 / np.median(v):,.0f} annotations/s on one core"
    )
    return 0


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

    sheet = contact_sheet(_scenarios(args.scenario, args.suite))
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
            progress=bar.update,
        )
    elapsed = time.perf_counter() - start
    print(
        f"wrote {written} frames to {args.out} in {elapsed:.1f} s ({written / elapsed:.0f} frames/s)",
        file=sys.stderr,
    )
    return 0


def _cmd_bench_render(args: argparse.Namespace) -> int:
    from cropfollow.camera import Camera
    from sim.bench import TARGET_FPS, bench_render
    from sim.scenario import suite

    print(
        f"bench render: 320x240, one core, {args.frames} frames x {args.repeats} repeats per scenario; target ≥ {TARGET_FPS:.0f} frames/s"
    )
    worst = float("inf")
    for sc in suite(args.suite):
        b = bench_render(sc, Camera.default(), args.frames, args.repeats)
        worst = min(worst, b.fps_median)
        print(
            f"{b.scenario:22} {b.fps_median:6.0f} frames/s (min {b.fps_min:.0f}, max {b.fps_max:.0f})  "
            f"frame p50 {b.frame_ms_p50:.2f} ms, p99 {b.frame_ms_p99:.2f} ms"
        )
    print(
        f"slowest scenario median: {worst:.0f} frames/s ({'meets' if worst >= TARGET_FPS else 'MISSES'} the target)"
    )
    return 0


def _cmd_merge_datasets(args: argparse.Namespace) -> int:
    from training.data import merge_datasets

    n_train, n_val = merge_datasets(args.base, args.add, args.out, args.seed)
    print(f"{args.out}: {n_train} training and {n_val} validation frames (from {args.base})")
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from training.model import ModelConfig
    from training.train import TrainConfig, train

    w, h = _parse_size(args.input_size)
    config = TrainConfig(
        data=str(args.data),
        out=str(args.out),
        model=ModelConfig(args.model, w, h, args.sigma),
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        init=str(args.init) if args.init else None,
        max_images=args.max_images,
        augment=not args.no_augment,
        init_checkpoint=str(args.init_checkpoint) if args.init_checkpoint else None,
        precision=args.precision,
    )

    def log(m: dict) -> None:
        print(
            f"epoch {m['epoch']}: loss {m['train_loss']:.4f}, val heading L1 {m['val_heading_l1_deg']:.2f}°, "
            f"d L1 {m['val_distance_l1']:.4f} ({m['seconds']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )

    train(config, resume=args.resume, log=log)
    return 0


def _cmd_keys_generate(args: argparse.Namespace) -> int:
    from cropfollow.modelpack import key_id, load_public_key, write_keypair

    private, public = write_keypair(args.out, args.name)
    print(
        f"wrote {private} (keep it secret) and {public}; key id {key_id(load_public_key(public))}"
    )
    return 0


def _cmd_model_export(args: argparse.Namespace) -> int:
    from training.export import export

    r = export(args.checkpoint, args.data, args.out, frames=args.frames)
    d = r.report["int8_vs_fp32_mean_l1"]
    print(
        f"exported {r.fp32} ({r.report['fp32_bytes'] / 1e6:.1f} MB) and {r.int8} ({r.report['int8_bytes'] / 1e6:.1f} MB); "
        f"torch vs onnxruntime max |Δ| {max(r.report['torch_vs_onnxruntime_max_abs'].values()):.1e}; "
        f"INT8 vs FP32 mean L1 {d['heading_deg']:.3f}° and {d['distance_ratio']:.4f}"
    )
    return 0


def _cmd_model_pack(args: argparse.Namespace) -> int:
    from training.packaging import pack_export

    data = pack_export(
        args.export,
        args.key,
        name=args.name,
        version=args.version,
        precision=args.precision,
        metrics_path=args.metrics,
    )
    tmp = args.out.with_name(args.out.name + ".partial")
    tmp.write_bytes(data)
    tmp.replace(args.out)
    print(f"wrote {args.out} ({len(data) / 1e6:.1f} MB)")
    return 0


def _verified(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from robot_agent.perception import Perception

    return Perception.from_file(args.package, args.key, threads=1)


def _cmd_model_verify(args: argparse.Namespace) -> int:
    from cropfollow.modelpack import PackageError

    try:
        perception = _verified(args)
    except PackageError as exc:
        print(f"cropfollow model verify: REFUSED {args.package}: {exc}", file=sys.stderr)
        return 1
    m = perception.package.manifest
    print(
        f"OK {args.package}: {m.name} {m.version} ({m.variant}, {m.precision}), signed by {m.signer}"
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
        f"{m.name} {m.version}  ({m.architecture}; {m.variant}, {m.precision}), created {m.created_utc}, signer {m.signer}"
    )
    print(
        f"input  {m.input_name}: RGB {inp['width']}x{inp['height']}, mean {inp['mean_rgb']}, std {inp['std_rgb']}"
    )
    print("outputs " + ", ".join(f"{o.name} [{o.unit}]" for o in m.outputs))
    print(f"training data {m.training.get('data')}, epochs {m.training.get('epochs_trained')}")
    for k, v in m.metrics.items():
        print(f"metric {k}: {v}")
    return 0


def _cmd_bench_perception(args: argparse.Namespace) -> int:
    from robot_agent.perception_bench import bench_perception

    if args.export is None:
        raise ValueError("give --export DIR (a folder written by `cropfollow model export`)")
    for line in bench_perception(args.export, args.frames, args.threads):
        print(line)
    return 0


def _cmd_bench_agent(args: argparse.Namespace) -> int:
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL
    from sim.realtime import bench_agent
    from sim.scenario import load_scenario

    if args.seconds <= 0:
        raise ValueError("--seconds must be positive")
    lines = bench_agent(
        load_scenario(args.scenario),
        args.seconds,
        args.perception,
        args.model or DEFAULT_MODEL,
        args.key or [DEFAULT_KEY],
        args.metrics or DEFAULT_METRICS,
    )
    for line in lines:
        print(line)
    return 0


def _cmd_bench_lidar(args: argparse.Namespace) -> int:
    from sim.lidar_check import lidar_check
    from sim.scenario import load_scenario

    names = args.scenario or ["late-straight", "late-curved", "late-gaps", "late-weeds-occlusion"]
    for name in names:
        for line in lidar_check(load_scenario(name), args.count):
            print(line)
    return 0


def _cmd_bench_control(args: argparse.Namespace) -> int:
    from robot_agent.control_bench import bench_control

    lines, _ = bench_control(args.steps, args.gap_states, args.seed, args.backend)
    for line in lines:
        print(line)
    return 0


def _cmd_bench_ingest(args: argparse.Namespace) -> int:
    import json

    from robot_agent.link_bench import bench_ingest

    lines, out = bench_ingest(args.robots, args.rate, args.seconds, not args.no_restart)
    for line in lines:
        print(line)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    ok = all(run["lost"] == 0 and run["duplicates"] == 0 for run in out.values())
    return 0 if ok else 1


def _cmd_bench_train(args: argparse.Namespace) -> int:
    from training.bench import bench_train
    from training.model import ModelConfig

    w, h = _parse_size(args.input_size)
    lines = bench_train(
        ModelConfig(args.model, w, h, True), args.batch_size, args.steps, args.repeats
    )
    for line in lines:
        print(line)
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
    )
    result = run_loop(spec)
    m = result.metrics
    lo, hi = m["m_per_intervention_95"]
    print(
        f"{m['scenario']} / {m['system']}{'' if m['imu'] else ' w/o IMU'} / {m['perception']}, "
        f"{m['fps']:g} FPS, {m['speed_mps']:g} m/s, seed {m['seed']}: {m['distance_m']:.1f} m"
        f"{'' if m['completed'] else ' (gave up: time limit)'}"
    )
    causes = ", ".join(f"{k} {v}" for k, v in m["interventions_by_cause"].items()) or "none"
    print(
        f"interventions: {m['interventions']} ({causes}); m per intervention "
        f"{m['m_per_intervention']:.0f} (95%: {lo:.0f}–{hi:.0f})"
    )
    print(
        f"cross-track RMSE {m['cross_track_rmse_m'] * 100:.1f} cm, p95 "
        f"{m['cross_track_p95_m'] * 100:.1f} cm; heading RMSE {m['heading_rmse_deg']:.2f}°; "
        f"control step p50 {m['control_p50_ms']:.2f} ms, p99 {m['control_p99_ms']:.2f} ms; "
        f"{m['realtime_factor']:.1f}x real time"
    )
    if args.json:
        write_json(m, args.json)
        trajectory_plot(result, args.json.with_suffix(".png"))
        print(f"wrote {args.json} and {args.json.with_suffix('.png')}")
    return 0


def _cmd_sim_eval(args: argparse.Namespace) -> int:
    from sim.evaluation import EvalConfig, run_eval
    from sim.scenario import load_scenario, suite

    scenarios = [load_scenario(s) for s in args.scenario] if args.scenario else suite(args.suite)
    studies = tuple(s.strip() for s in args.studies.split(",") if s.strip())
    unknown = set(studies) - {"systems", "fps", "speed", "gaps"}
    if unknown:
        raise ValueError(f"unknown --studies {sorted(unknown)}; choose from systems,fps,speed,gaps")
    if args.seeds < 1:
        raise ValueError("--seeds must be at least 1")
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_METRICS, DEFAULT_MODEL

    config = EvalConfig(
        tuple(scenarios),
        seeds=tuple(range(args.seeds)),
        distance_m=args.distance,
        perception=args.perception,
        studies=studies,
        metrics_path=args.metrics or DEFAULT_METRICS,
        model_path=args.model or DEFAULT_MODEL,
        key_paths=tuple(args.key or [DEFAULT_KEY]),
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
    )
    try:
        runs = serve(spec, log=lambda m: print(m, flush=True))
    except KeyboardInterrupt:
        return 0
    except PermissionError as exc:
        raise ValueError(str(exc)) from exc
    print(f"served {runs} run(s)")
    return 0


def _cmd_sim_fleet_demo(args: argparse.Namespace) -> int:
    from sim.fleet_demo import fleet_demo

    fleet_demo(
        args.out,
        args.robots,
        args.runs,
        args.row_length,
        args.perception,
        log=lambda m: print(m, flush=True),
    )
    return 0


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


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from training.evaluate import evaluate

    m = evaluate(args.model, args.data, args.report, keys=args.key, split=args.split)
    r = m["baseline_over_model_mean_l1"]
    h, d = m["model_l1"]["heading_deg"], m["model_l1"]["distance_ratio"]
    print(
        f"{m['frames']} frames ({m['split']}): heading L1 mean {h['mean']:.2f}°, d L1 mean {d['mean']:.4f}; "
        f"baseline/model {r['heading_deg']:.1f}x and {r['distance_ratio']:.1f}x; report in {args.report / 'report.md'}"
    )
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from training import studies
    from training.model import ModelConfig
    from training.train import TrainConfig

    w, h = _parse_size(args.input_size)
    base = TrainConfig(
        data=str(args.data),
        out="",
        model=ModelConfig(args.model, w, h, args.sigma),
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        init=str(args.init) if args.init else None,
    )
    if args.study == "data-efficiency":
        sizes = [None if v.strip() == "all" else int(v) for v in args.sizes.split(",")]
        rows = studies.data_efficiency(base, args.out, sizes)
    elif args.study == "growth-stage":
        rows = studies.growth_stage(base, args.out)
    else:
        rows = studies.crop_transfer(base, args.out, [int(v) for v in args.k.split(",")])
    print((args.out / "table.md").read_text())
    return 0 if rows else 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Handler = args.handler
    try:
        return handler(args)
    except (ValueError, OSError) as exc:
        # CameraError and AnnotationError are ValueErrors with messages written for people.
        print(f"cropfollow {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
