"""Keypoint labels for a dataset folder, from the same annotations as φ and d.

Every frame of a dataset has an annotation in ``annotations.jsonl`` (the simulator writes it;
``cropfollow label`` and ``cropfollow dataset import`` keep the hand annotation) and a camera:
the frame's own (labels.csv's ``camera_*`` columns, written by ``sim dataset
--randomise-camera``), else the folder's ``camera.json``, else the simulator's default camera.
The keypoints (``cropfollow.keypoints``) are found in that camera's image and scaled to the
network's input size; the camera, resized the same way, and the frame's attitude (labels.csv's
``roll_deg`` and ``pitch_deg``, else the annotation's own) are what decoding needs.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from cropfollow.camera import Camera, CameraError, camera_from_label_row
from cropfollow.keypoints import (
    KeypointError,
    down_from_attitude,
    keypoints_from_annotation,
    scale_keypoints,
)
from cropfollow.rows import Annotation, AnnotationError, label_from_annotation
from training.data import DataError, LabelRow
from training.keypoint_model import X_SPAN_WIDTHS, Y_SPAN_HEIGHTS


@dataclass
class KeypointTargets:
    """Per frame: keypoints in input pixels (N, 6), which are inside the bins (N, 6), the
    camera at input size, and gravity in the camera frame (N, 3)."""

    points_px: NDArray[np.float32]
    valid: NDArray[np.bool_]
    cameras: list[Camera]
    down: NDArray[np.float64]


def _camera_of(row: dict[str, str], folder_camera: Camera) -> Camera:
    """The frame's camera: its ``camera_*`` columns (sim dataset --randomise-camera), lens
    distortion included, else the folder's camera."""
    try:
        cam = camera_from_label_row(row)
    except CameraError as exc:
        raise DataError(f"labels.csv, {row.get('image')}: {exc}") from exc
    return folder_camera if cam is None else cam


def read_keypoint_targets(
    root: Path, rows: list[LabelRow], width: int, height: int
) -> KeypointTargets:
    """The keypoint labels of ``rows`` (in that order) for a width x height network input."""
    ann_path = root / "annotations.jsonl"
    if not ann_path.is_file():
        raise DataError(
            f"{root} has no annotations.jsonl: the keypoint family learns from the row lines "
            "of each frame's annotation (datasets from `cropfollow sim dataset`, `cropfollow "
            "label` and `cropfollow dataset import` have it)"
        )
    annotations: dict[str, Annotation] = {}
    with ann_path.open(encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                ann = Annotation.from_dict(json.loads(line))
            except (json.JSONDecodeError, AnnotationError) as exc:
                raise DataError(f"{ann_path}:{n}: {exc}") from exc
            annotations[ann.image] = ann
    table: dict[str, dict[str, str]] = {}
    with (root / "labels.csv").open(newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            table[r["image"]] = r
    folder_camera = Camera.default()
    if (root / "camera.json").is_file():
        try:
            folder_camera = Camera.load(root / "camera.json")
        except CameraError as exc:
            raise DataError(str(exc)) from exc
    n = len(rows)
    points = np.zeros((n, 6), np.float32)
    valid = np.zeros((n, 6), bool)
    down = np.zeros((n, 3))
    cameras: list[Camera] = []
    x_lo, x_hi = (s * width for s in X_SPAN_WIDTHS)
    y_lo, y_hi = (s * height for s in Y_SPAN_HEIGHTS)
    for i, row in enumerate(rows):
        ann = annotations.get(row.image)
        if ann is None:
            raise DataError(f"{ann_path} has no annotation for {row.image} (listed in labels.csv)")
        raw = table.get(row.image, {})
        cam = _camera_of(raw, folder_camera)
        small = cam.resized(width, height)
        cameras.append(small)
        if raw.get("roll_deg") and raw.get("pitch_deg"):
            roll, pitch = float(raw["roll_deg"]), float(raw["pitch_deg"])
        else:
            label = label_from_annotation(ann, cam)
            roll, pitch = label.roll_deg, label.pitch_deg
        down[i] = down_from_attitude(roll, pitch)
        try:
            kp = scale_keypoints(keypoints_from_annotation(ann, cam), cam, width, height)
        except KeypointError:
            continue  # no keypoints: the frame still trains nothing here, it is masked out
        points[i] = kp
        xs, ys = kp[0::2], kp[1::2]
        valid[i, 0::2] = (xs > x_lo) & (xs < x_hi)
        valid[i, 1::2] = (ys > y_lo) & (ys < y_hi)
    return KeypointTargets(points, valid, cameras, down)
