"""Training data: drive rows the way the paper's data was collected and keep labelled frames.

Each *run* is one drive down a freshly generated field of one scenario: a zig-zag driver
(a person with a remote) weaves across the lane, so headings spread to about ±30° and the
ratio d to about 0.1–0.9, and a frame is kept every ``frame_spacing_m`` of travel. Contact
with plants is not an intervention here: a teleoperated robot brushing leaves is data.
Every kept frame gets its label from the simulator's pose and an annotation drawn by
``cropfollow.rows.annotation_from_pose``. Runs are independent and seeded, so the output is
the same for the same seed whatever the number of worker processes.

With ``randomise_camera`` each run also draws its own camera mount (height, pitch, roll) and
field of view (a network trained on one mount learns that mount), renders
and annotates its frames with that camera, and records it in labels.csv's ``camera_*``
columns. Without it the output is exactly what it always was.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from cropfollow.camera import Camera
from sim.scenario import Scenario
from sim.world import SimWorld

LABEL_COLUMNS = (
    "image",
    "heading_deg",
    "distance_ratio",
    "run",
    "crop",
    "growth_stage",
    "scenario",
    "s_m",
    "lane_width_m",
    "roll_deg",
    "pitch_deg",
)
# Extra columns written only with randomise_camera: each frame's camera and mount, so that
# evaluation can break results down by mount and relabel the annotations with their camera.
CAMERA_COLUMNS = (
    "camera_height_m",
    "camera_pitch_deg",
    "camera_roll_deg",
    "camera_hfov_deg",
    "camera_fx_px",
    "camera_fy_px",
    "camera_cx_px",
    "camera_cy_px",
)
# Per-run camera mount ranges, uniform: design choices bracketing the default mount
# (sim/scenario.py CameraSpec: 0.32 m, 10° down): from slightly up through level to well
# down, a camera fitted slightly crooked, and the heights of small under-canopy robots.
# Pitch is down positive and roll positive when the camera's right side goes down
# (cropfollow/camera.py). Terrain roll and pitch still add to the mount.
MOUNT_PITCH_DEG = (-5.0, 15.0)  # [°] design choice, around the default 10°
MOUNT_ROLL_DEG = (-5.0, 5.0)  # [°] design choice: a crooked fitting, not a tipped robot
MOUNT_HEIGHT_M = (0.2, 0.6)  # [m] design choice, around the default 0.32 m
# Horizontal field of view 2·atan(width / 2fx), uniform. A design choice like the mount:
# to vary but gives no range; this one brackets the default camera's ≈101° (the OV2710's
# calibration at 320x240), from narrower lenses up to the widest for which a pinhole without
# distortion (not modelled) is still a fair stand-in.
MOUNT_HFOV_DEG = (80.0, 115.0)
FRAME_SPACING_M = 0.25  # travel between kept frames
MAX_HEADING_DEG = 30.0  # zig-zag runs as the paper collected its data ("Data Collection and Ground Truthing"); ±30° covers its headings
MAX_LATERAL_M = 0.24  # body-centre weave; with the camera ahead of it d spans ~0.1–0.9
DATA_PHYSICS_HZ = 50.0
STRAIGHT_SHARE = 0.2  # share of legs that are straight stretches rather than weaves
STRAIGHT_STRETCH_M = (0.5, 1.5)  # length of a straight stretch, uniform


class DatasetError(ValueError):
    """A dataset that cannot be written where asked; the message says why."""


@dataclass
class ZigZagDriver:
    """Weaves across the lane: legs towards alternating lateral targets at capped headings,
    and now and then a straight stretch at the current offset — the near-zero headings a
    controlled robot spends most of its time at, which pure weaving samples too thinly."""

    rng: np.random.Generator
    speed_mps: float
    target_m: float = 0.0
    heading_cap_rad: float = math.radians(15.0)
    hold_steps: int = 0  # physics steps left on a straight stretch

    def command(self, lateral_m: float, heading_rad: float, dt_s: float) -> tuple[float, float]:
        noise = 0.1 * float(self.rng.standard_normal())
        if self.hold_steps > 0:
            self.hold_steps -= 1
            return self.speed_mps, 3.0 * (0.0 - heading_rad) + 2.0 * (
                self.target_m - lateral_m
            ) + noise
        if abs(lateral_m - self.target_m) < 0.03 or self.target_m == 0.0:
            if self.target_m != 0.0 and self.rng.uniform() < STRAIGHT_SHARE:
                stretch_m = float(self.rng.uniform(*STRAIGHT_STRETCH_M))
                self.hold_steps = round(stretch_m / max(self.speed_mps, 0.1) / dt_s)
                self.target_m = lateral_m
                return self.speed_mps, 3.0 * (0.0 - heading_rad) + noise
            side = -1.0 if self.target_m > 0 else 1.0
            self.target_m = side * float(self.rng.uniform(0.03, MAX_LATERAL_M))
            self.heading_cap_rad = math.radians(float(self.rng.uniform(5.0, MAX_HEADING_DEG)))
        want = float(
            np.clip(4.0 * (self.target_m - lateral_m), -self.heading_cap_rad, self.heading_cap_rad)
        )
        return self.speed_mps, 3.0 * (want - heading_rad) + noise


@dataclass(frozen=True)
class CameraMount:
    """One run's camera: mount height, pitch (down positive), roll, horizontal field of view."""

    height_m: float
    pitch_deg: float
    roll_deg: float
    hfov_deg: float

    def camera(self) -> Camera:
        """The default camera with this field of view: fx and fy scaled alike (the default's
        pixel aspect kept), principal point and the 320x240 size unchanged."""
        base = Camera.default()
        fx = 0.5 * base.width / math.tan(0.5 * math.radians(self.hfov_deg))
        scale = fx / base.fx
        return replace(base, fx=fx, fy=base.fy * scale)


def draw_camera_mount(rng: np.random.Generator) -> CameraMount:
    """A camera mount drawn uniformly from the MOUNT_* ranges."""
    return CameraMount(
        height_m=float(rng.uniform(*MOUNT_HEIGHT_M)),
        pitch_deg=float(rng.uniform(*MOUNT_PITCH_DEG)),
        roll_deg=float(rng.uniform(*MOUNT_ROLL_DEG)),
        hfov_deg=float(rng.uniform(*MOUNT_HFOV_DEG)),
    )


@dataclass(frozen=True)
class RunSpec:
    run: int
    scenario: Scenario
    frames: int
    out_dir: str
    image_format: str
    mount: CameraMount | None = None  # None: the scenario's mount and the default camera


def _drive_run(spec: RunSpec) -> list[tuple[dict[str, str], dict]]:
    """Drive one run; write its images; return (label row, annotation) per kept frame."""
    import cv2

    cv2.setNumThreads(1)
    sc = spec.scenario
    rng = np.random.default_rng([sc.seed, 99])
    mount = spec.mount
    camera = None
    camera_cols: dict[str, str] = {}
    if mount is not None:
        sc = replace(
            sc, camera=replace(sc.camera, height_m=mount.height_m, pitch_deg=mount.pitch_deg)
        )
        camera = mount.camera()
        camera_cols = {
            "camera_height_m": f"{mount.height_m:.4f}",
            "camera_pitch_deg": f"{mount.pitch_deg:.4f}",
            "camera_roll_deg": f"{mount.roll_deg:.4f}",
            "camera_hfov_deg": f"{mount.hfov_deg:.4f}",
            "camera_fx_px": f"{camera.fx:.6f}",
            "camera_fy_px": f"{camera.fy:.6f}",
            "camera_cx_px": f"{camera.cx:.6f}",
            "camera_cy_px": f"{camera.cy:.6f}",
        }
    world = SimWorld(
        sc, camera, physics_hz=DATA_PHYSICS_HZ, interventions=False, render_frames=False
    )
    driver = ZigZagDriver(rng, speed_mps=sc.robot.speed_mps * float(rng.uniform(0.7, 1.3)))
    rows: list[tuple[dict[str, str], dict]] = []
    next_keep = float(rng.uniform(0.5, 1.5))
    image_dir = Path(spec.out_dir) / "images"
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, 92]
        if spec.image_format == "jpg"
        else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    )
    while len(rows) < spec.frames and not world.done:
        _, e, heading = world.lane_position()
        world.drive.command(*driver.command(e, heading, 1.0 / DATA_PHYSICS_HZ))
        world.step()
        if world.distance_m < next_keep:
            continue
        next_keep += FRAME_SPACING_M
        pose = world.camera_pose()
        if mount is not None:
            # the mount's roll about the optical axis, on top of the terrain's
            pose = replace(pose, roll_rad=pose.roll_rad + math.radians(mount.roll_deg))
        truth = world.truth(pose)
        if truth.annotation is None:
            continue  # the camera is outside the lane or a row is out of view
        name = f"images/r{spec.run:04d}_f{len(rows):05d}.{spec.image_format}"
        frame = world.render(pose, dt_s=FRAME_SPACING_M / max(driver.speed_mps, 0.1))
        if not cv2.imwrite(str(image_dir / Path(name).name), frame, params):
            raise DatasetError(f"could not write {image_dir / Path(name).name}")
        ann = truth.annotation.to_dict()
        ann["image"] = name
        rows.append(
            (
                {
                    "image": name,
                    "heading_deg": f"{truth.heading_deg:.4f}",
                    "distance_ratio": f"{truth.distance_ratio:.5f}",
                    "run": str(spec.run),
                    "crop": sc.crop.kind,
                    "growth_stage": sc.crop.growth_stage,
                    "scenario": sc.name,
                    "s_m": f"{truth.s_m:.3f}",
                    "lane_width_m": f"{truth.d_left_m + truth.d_right_m:.4f}",
                    "roll_deg": f"{truth.roll_deg:.4f}",
                    "pitch_deg": f"{truth.pitch_deg:.4f}",
                    **camera_cols,
                },
                ann,
            )
        )
    return rows


def plan_runs(
    scenarios: list[Scenario],
    count: int,
    seed: int,
    frames_per_run: int,
    out_dir: Path,
    image_format: str,
    *,
    randomise_camera: bool = False,
) -> list[RunSpec]:
    """Runs cycle through the scenarios; each gets its own field seed, and with
    ``randomise_camera`` its own camera mount drawn from that seed."""
    runs = []
    made = 0
    i = 0
    while made < count:
        frames = min(frames_per_run, count - made)
        base = scenarios[i % len(scenarios)]
        run_seed = seed * 100_003 + i
        # its own stream, so that the driver's and the field's draws stay as without it
        mount = (
            draw_camera_mount(np.random.default_rng([run_seed, 16])) if randomise_camera else None
        )
        runs.append(RunSpec(i, base.with_seed(run_seed), frames, str(out_dir), image_format, mount))
        made += frames
        i += 1
    return runs


def write_dataset(
    scenarios: list[Scenario],
    count: int,
    out_dir: Path,
    seed: int,
    *,
    workers: int | None = None,
    frames_per_run: int = 200,
    image_format: str = "jpg",
    randomise_camera: bool = False,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Write ``count`` labelled frames to ``out_dir``; return how many were written.

    ``randomise_camera`` draws each run's camera mount and field of view (``CameraMount``)
    and adds the ``CAMERA_COLUMNS`` to labels.csv. Refuses a folder that already holds a
    dataset, so nothing stored is overwritten.
    """
    if count <= 0:
        raise DatasetError(f"--count must be positive, got {count}")
    if image_format not in ("jpg", "png"):
        raise DatasetError(f"image format must be jpg or png, got {image_format!r}")
    if (out_dir / "labels.csv").exists() or (out_dir / "images").exists():
        raise DatasetError(
            f"{out_dir} already holds a dataset; choose a new folder (nothing was changed)"
        )
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    runs = plan_runs(
        scenarios,
        count,
        seed,
        frames_per_run,
        out_dir,
        image_format,
        randomise_camera=randomise_camera,
    )
    workers = max(1, min(workers or os.cpu_count() or 1, len(runs)))
    results: dict[int, list[tuple[dict[str, str], dict]]] = {}
    if workers == 1:
        for spec in runs:
            results[spec.run] = _drive_run(spec)
            if progress:
                progress(len(results[spec.run]))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(_drive_run, spec): spec.run for spec in runs}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                if progress:
                    progress(len(results[futures[fut]]))
    labels_tmp = out_dir / "labels.csv.partial"
    ann_tmp = out_dir / "annotations.jsonl.partial"
    written = 0
    with (
        labels_tmp.open("w", newline="", encoding="utf-8") as lf,
        ann_tmp.open("w", encoding="utf-8") as af,
    ):
        columns = (*LABEL_COLUMNS, *CAMERA_COLUMNS) if randomise_camera else LABEL_COLUMNS
        writer = csv.DictWriter(lf, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for run in sorted(results):
            for row, ann in results[run]:
                writer.writerow(row)
                af.write(json.dumps(ann) + "\n")
                written += 1
    labels_tmp.replace(out_dir / "labels.csv")
    ann_tmp.replace(out_dir / "annotations.jsonl")
    return written
