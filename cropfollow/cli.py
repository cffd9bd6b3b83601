"""The domain's commands — `cropfollow label`, `camera`, `gt`, `keys` — and the types every
package's ``register`` uses to add its own subcommands to the root command.

The root parser and ``main`` live in the top layer (``cropfollow_tools.cli``), which
assembles every package's commands. argparse only at import time; handlers import what they
run.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TextIO

Handler = Callable[[argparse.Namespace], int]
# What ``parser.add_subparsers()`` returns: the object each package adds its commands to.
Subparsers = argparse._SubParsersAction  # type: ignore[type-arg]
# Command groups that several packages add actions to (e.g. "model": training exports and
# packs, the robot verifies), by name → the group's ACTION subparsers. The top layer makes them.
Groups = Mapping[str, Subparsers]


def register(sub: Subparsers, groups: Groups) -> None:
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


def load_camera(path: Path | None):  # type: ignore[no-untyped-def]
    from cropfollow.camera import Camera

    return Camera.default() if path is None else Camera.load(path)


def _cmd_label(args: argparse.Namespace) -> int:
    from cropfollow.labelling import label_lines

    camera = load_camera(args.camera)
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


def parse_size(text: str) -> tuple[int, int]:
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

    w, h = parse_size(args.size)
    camera = Camera.default().resized(w, h)
    text = json.dumps(camera.to_dict(), indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
    return 0


def _cmd_camera_show(args: argparse.Namespace) -> int:
    import math

    camera = load_camera(args.camera)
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

    camera = load_camera(args.camera)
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

    camera = load_camera(args.camera)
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

    camera = load_camera(args.camera)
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


def _cmd_keys_generate(args: argparse.Namespace) -> int:
    from cropfollow.modelpack import key_id, load_public_key, write_keypair

    private, public = write_keypair(args.out, args.name)
    print(
        f"wrote {private} (keep it secret) and {public}; key id {key_id(load_public_key(public))}"
    )
    return 0
