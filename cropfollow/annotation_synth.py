"""Synthetic annotations from random poses, and the round-trip study of the ground truthing.

A pose is drawn over the ranges the robot meets (roll ±10°, pitch 0–30°, heading ±35°,
d 0.1–0.9, lane width 0.5–1.0 m, camera height 0.2–0.6 m), ``rows.annotation_from_pose``
draws what an annotator would mark, Gaussian noise is added to every endpoint, and
``rows.label_from_annotation`` must recover the pose. The same draws feed the CLI's
``gt synth`` (files for annotation tools and pipelines) and ``gt check`` (the error table).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import (
    AnnotationError,
    StalkHorizon,
    annotation_from_pose,
    label_from_annotation,
)

ROLL_RANGE_DEG = (-10.0, 10.0)  # bumpy terrain tilts the robot about this far
PITCH_RANGE_DEG = (0.0, 30.0)  # camera mount and terrain
HEADING_RANGE_DEG = (-35.0, 35.0)  # the paper's zig-zag data reach about this far
RATIO_RANGE = (0.1, 0.9)  # nearer a row than 0.1 of the lane is a collision
LANE_WIDTH_RANGE_M = (0.5, 1.0)  # narrow soybean to wide corn; corn is 0.76 m
CAMERA_HEIGHT_RANGE_M = (0.2, 0.6)  # small robots; TerraSentia's camera sits near 0.3 m

Mode = Literal["horizon", "stalks"]


@dataclass(frozen=True)
class Truth:
    """The pose an annotation was drawn from."""

    image: str
    mode: Mode
    heading_deg: float
    distance_ratio: float
    roll_deg: float
    pitch_deg: float
    lane_width_m: float
    camera_height_m: float


def random_truth(rng: np.random.Generator, image: str, mode: Mode) -> Truth:
    return Truth(
        image=image,
        mode=mode,
        heading_deg=float(rng.uniform(*HEADING_RANGE_DEG)),
        distance_ratio=float(rng.uniform(*RATIO_RANGE)),
        roll_deg=float(rng.uniform(*ROLL_RANGE_DEG)),
        pitch_deg=float(rng.uniform(*PITCH_RANGE_DEG)),
        lane_width_m=float(rng.uniform(*LANE_WIDTH_RANGE_M)),
        camera_height_m=float(rng.uniform(*CAMERA_HEIGHT_RANGE_M)),
    )


def noisy_annotation(
    truth: Truth, camera: Camera, noise_px: float, rng: np.random.Generator
) -> dict[str, Any]:
    """The annotation of ``truth`` as a JSON-ready dict, endpoints jittered by N(0, noise_px²).

    Jittered points are kept inside the image, as an annotation tool would.
    """
    pose = CameraPose(truth.camera_height_m, truth.roll_deg, truth.pitch_deg, truth.heading_deg)
    ann = annotation_from_pose(
        camera,
        pose,
        truth.lane_width_m,
        truth.distance_ratio,
        image=truth.image,
        horizon_visible=truth.mode == "horizon",
    )
    data = ann.to_dict()
    if truth.mode == "horizon" and data["horizon"] is None:
        raise ValueError(f"the horizon of {truth.image} is outside the image")
    if truth.mode == "stalks" and len(data["stalks"]) < 2:
        raise ValueError(f"fewer than two stalks of {truth.image} are visible")
    if truth.mode == "horizon":
        data["stalks"] = []
    lo = np.array([-0.5, -0.5])
    hi = np.array([camera.width - 0.5, camera.height - 0.5])

    def jitter(segment: list[list[float]]) -> list[list[float]]:
        p = (
            np.asarray(segment) + rng.normal(0.0, noise_px, (2, 2))
            if noise_px > 0
            else np.asarray(segment)
        )
        return np.round(np.clip(p, lo, hi), 3).tolist()

    for key in ("horizon", "left_row", "right_row"):
        if data[key] is not None:
            data[key] = jitter(data[key])
    data["stalks"] = [jitter(s) for s in data["stalks"]]
    return data


def synthesize(
    camera: Camera,
    count: int,
    noise_px: float,
    seed: int,
    modes: tuple[Mode, ...] = ("horizon", "stalks"),
) -> Iterator[tuple[Truth, dict[str, Any]]]:
    """``count`` (truth, annotation) pairs, modes alternating; the same seed gives the same data."""
    rng = np.random.default_rng(seed)
    made = 0
    attempts = 0
    while made < count:
        attempts += 1
        if attempts > 20 * count + 100:
            raise RuntimeError("could not draw visible rows from this camera; check its intrinsics")
        truth = random_truth(rng, f"synthetic_{made:06d}.png", modes[made % len(modes)])
        try:
            yield truth, noisy_annotation(truth, camera, noise_px, rng)
        except ValueError:
            continue  # that pose shows too little to annotate; draw another
        made += 1


@dataclass(frozen=True)
class ErrorStats:
    """Absolute errors of one quantity over a study: median, 95th percentile, maximum."""

    median: float
    p95: float
    max: float


@dataclass(frozen=True)
class StudyResult:
    mode: Mode
    count: int
    rejected: int
    heading_deg: ErrorStats
    distance_ratio: ErrorStats
    roll_deg: ErrorStats
    pitch_deg: ErrorStats


def roundtrip_study(
    camera: Camera,
    count: int,
    noise_px: float,
    seed: int,
    mode: Mode,
    stalk_horizon: StalkHorizon = "through-vanishing-point",
) -> StudyResult:
    """Label ``count`` synthetic annotations of one mode and measure the absolute errors.

    ``rejected`` counts the annotations that ``label_from_annotation`` refused.
    """
    errors: list[tuple[float, float, float, float]] = []
    rejected = 0
    for truth, data in synthesize(camera, count, noise_px, seed, modes=(mode,)):
        try:
            label = label_from_annotation(data, camera, stalk_horizon=stalk_horizon)
        except AnnotationError:
            rejected += 1
            continue
        errors.append(
            (
                abs(label.heading_deg - truth.heading_deg),
                abs(label.distance_ratio - truth.distance_ratio),
                abs(label.roll_deg - truth.roll_deg),
                abs(label.pitch_deg - truth.pitch_deg),
            )
        )
    e = np.asarray(errors) if errors else np.full((1, 4), math.nan)

    def stats(col: int) -> ErrorStats:
        v = e[:, col]
        return ErrorStats(float(np.median(v)), float(np.percentile(v, 95)), float(np.max(v)))

    return StudyResult(mode, count, rejected, stats(0), stats(1), stats(2), stats(3))
