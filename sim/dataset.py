"""Training data: drive rows the way the paper's data was collected and keep labelled frames.

Each *run* is one drive down a freshly generated field of one scenario: a zig-zag driver
(a person with a remote) weaves across the lane, so headings spread to about ±30° and the
ratio d to about 0.1–0.9, and a frame is kept every ``frame_spacing_m`` of travel. Contact
with plants is not an intervention here: a teleoperated robot brushing leaves is data.
Every kept frame gets its label from the simulator's pose and an annotation drawn by
``cropfollow.rows.annotation_from_pose``. Runs are independent and seeded, so the output is
the same for the same seed whatever the number of worker processes.

With ``randomise_camera`` each run also draws its own camera (``sim/dataset_camera.py``):
mount height, pitch and roll, field of view, image size and pixel aspect from a list of real
sensor modes, and a barrel lens distortion (a network trained on one camera learns that
camera). The run renders its frames as that lens records them (a pinhole render remapped
through the distortion) and records the camera in labels.csv's ``camera_*`` columns
(``camera_from_row`` rebuilds it). The annotations stay in the *pinhole* (undistorted) pixel
coordinates of the run's camera matrix, so ``cropfollow.rows`` reads them with K alone, and
the labels (φ, d) do not depend on the lens. With ``randomise_robot`` each run also draws a
robot size (``sim/dataset_robot.py``: track, footprint, the camera's place on the body, how
far it weaves) and records it in ``robot_*`` columns. Without either the output is exactly
what it always was.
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

from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import Annotation, annotation_from_pose
from sim.dataset_camera import (
    CAMERA_COLUMNS,
    CameraMount,
    LensRemap,
    SensorNoise,
    draw_camera_mount,
)
from sim.dataset_robot import ROBOT_COLUMNS, RobotSize, draw_robot_size
from sim.scenario import Scenario
from sim.world import FrameTruth, SimWorld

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
    max_lateral_m: float = MAX_LATERAL_M  # a wider robot weaves less (sim/dataset_robot.py)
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
            self.target_m = side * float(self.rng.uniform(0.03, self.max_lateral_m))
            self.heading_cap_rad = math.radians(float(self.rng.uniform(5.0, MAX_HEADING_DEG)))
        want = float(
            np.clip(4.0 * (self.target_m - lateral_m), -self.heading_cap_rad, self.heading_cap_rad)
        )
        return self.speed_mps, 3.0 * (want - heading_rad) + noise


@dataclass(frozen=True)
class RunSpec:
    run: int
    scenario: Scenario
    frames: int
    out_dir: str
    image_format: str
    mount: CameraMount | None = None  # None: the scenario's mount and the default camera
    robot: RobotSize | None = None  # None: the scenario's robot (TerraSentia's size)


def _annotation(truth: FrameTruth, camera: Camera, scenario: Scenario) -> Annotation | None:
    """What ``SimWorld.truth`` annotates, in ``camera``'s pinhole pixels (the world renders
    a larger canvas with a lensed camera); None where the camera left the lane or a row is
    out of view."""
    if not 0.0 < truth.distance_ratio < 1.0:
        return None
    pose = CameraPose(truth.height_m, truth.roll_deg, truth.pitch_deg, truth.heading_deg)
    try:
        return annotation_from_pose(
            camera,
            pose,
            truth.d_left_m + truth.d_right_m,
            truth.distance_ratio,
            horizon_visible=not scenario.canopy_closed,
        )
    except ValueError:
        return None


def _drive_run(spec: RunSpec) -> list[tuple[dict[str, str], dict]]:
    """Drive one run; write its images; return (label row, annotation) per kept frame."""
    import cv2

    cv2.setNumThreads(1)
    sc = spec.scenario
    rng = np.random.default_rng([sc.seed, 99])
    mount = spec.mount
    robot_cols: dict[str, str] = {}
    max_weave_m = MAX_LATERAL_M
    if spec.robot is not None:
        sc = spec.robot.applied_to(sc)
        robot_cols = spec.robot.columns()
        max_weave_m = spec.robot.max_weave_m(MAX_LATERAL_M)
    lens: LensRemap | None = None
    noise: SensorNoise | None = None
    camera_cols: dict[str, str] = {}
    if mount is not None:
        camera = mount.camera()
        camera_cols = mount.columns(camera)
        lens = LensRemap(camera)
        # the renderer draws the pinhole canvas without noise; the sensor adds it behind
        # the lens, at the recorded frame's size
        noise = SensorNoise(
            sc.camera.noise_std,
            camera.width,
            camera.height,
            np.random.default_rng([sc.seed, 16, 1]),
        )
        sc = replace(
            sc, camera=replace(sc.camera, height_m=mount.height_m, pitch_deg=mount.pitch_deg)
        )
        render_sc = replace(sc, camera=replace(sc.camera, noise_std=0.0))
        world = SimWorld(
            render_sc,
            lens.canvas,
            physics_hz=DATA_PHYSICS_HZ,
            interventions=False,
            render_frames=False,
        )
    else:
        world = SimWorld(
            sc, None, physics_hz=DATA_PHYSICS_HZ, interventions=False, render_frames=False
        )
    driver = ZigZagDriver(
        rng,
        speed_mps=sc.robot.speed_mps * float(rng.uniform(0.7, 1.3)),
        max_lateral_m=max_weave_m,
    )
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
        if lens is None:
            truth = world.truth(pose)
            annotation = truth.annotation
        else:
            truth = world.truth(pose, annotation=False)
            annotation = _annotation(truth, lens.camera, sc)
        if annotation is None:
            continue  # the camera is outside the lane or a row is out of view
        name = f"images/r{spec.run:04d}_f{len(rows):05d}.{spec.image_format}"
        frame = world.render(pose, dt_s=FRAME_SPACING_M / max(driver.speed_mps, 0.1))
        if lens is not None and noise is not None:
            frame = noise.apply(lens.apply(frame))
        if not cv2.imwrite(str(image_dir / Path(name).name), frame, params):
            raise DatasetError(f"could not write {image_dir / Path(name).name}")
        ann = annotation.to_dict()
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
                    **robot_cols,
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
    randomise_robot: bool = False,
) -> list[RunSpec]:
    """Runs cycle through the scenarios; each gets its own field seed, and with
    ``randomise_camera`` its own camera mount drawn from that seed (``randomise_robot``: its
    own robot size)."""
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
        robot = draw_robot_size(np.random.default_rng([run_seed, 17])) if randomise_robot else None
        runs.append(
            RunSpec(i, base.with_seed(run_seed), frames, str(out_dir), image_format, mount, robot)
        )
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
    randomise_robot: bool = False,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Write ``count`` labelled frames to ``out_dir``; return how many were written.

    ``randomise_camera`` draws each run's camera (``CameraMount``: mount, field of view,
    sensor mode, lens) and adds the ``CAMERA_COLUMNS`` to labels.csv; ``randomise_robot``
    draws each run's robot size (``RobotSize``) and adds the ``ROBOT_COLUMNS``. Refuses a folder that already holds a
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
        randomise_robot=randomise_robot,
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
        columns = (
            *LABEL_COLUMNS,
            *(CAMERA_COLUMNS if randomise_camera else ()),
            *(ROBOT_COLUMNS if randomise_robot else ()),
        )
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
