"""`cropfollow dataset import`: a farm's own frames, from any camera, as a dataset folder.

DIR holds the images and ``annotations.jsonl`` (DESIGN.md's annotation format, one frame a
line; ``image`` is the image's path inside DIR). Each annotation goes through the paper's
ground-truthing geometry with that camera's calibration (``cropfollow.rows``); the frames it
accepts are copied to ``OUT/images/`` and listed in ``OUT/labels.csv`` with the columns of
`cropfollow sim dataset`. The run of a frame is its image's folder inside DIR (one folder per
drive down a row keeps training's split by run honest) or ``--run``. An annotation the
geometry refuses, or whose image is missing or unreadable, is reported with its line and
skipped; the rest are imported.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import cv2

from cropfollow.camera import Camera
from cropfollow.rows import Annotation, AnnotationError, label_from_annotation, undistort_annotation

IMPORT_COLUMNS = (
    "image", "heading_deg", "distance_ratio", "run", "crop", "growth_stage", "roll_deg",
    "pitch_deg", "source",
)  # fmt: skip


class DatasetImportError(ValueError):
    """A folder that cannot be imported at all; the message says why."""


@dataclass(frozen=True)
class ImportResult:
    imported: int
    refused: int
    runs: int


def import_dataset(
    src: Path,
    out: Path,
    camera: Camera,
    err: TextIO,
    *,
    run: str | None = None,
    crop: str = "",
    growth_stage: str = "",
) -> ImportResult:
    annotations = src / "annotations.jsonl"
    if not annotations.is_file():
        raise DatasetImportError(
            f"{src} has no annotations.jsonl: one JSON annotation per line, its 'image' the "
            "image's path inside the folder (docs/ground-truthing.md)"
        )
    if (out / "labels.csv").exists():
        raise DatasetImportError(
            f"{out} already holds a dataset (labels.csv); give a new --out folder"
        )
    (out / "images").mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, str]] = []
    kept: list[dict] = []  # the annotations, renamed: the keypoint family learns from them
    refused = 0
    with annotations.open(encoding="utf-8") as f:
        for number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{annotations}:{number}"
            try:
                data = json.loads(line)
            except json.JSONDecodeError as exc:
                print(f"{where}: not valid JSON ({exc.msg} at column {exc.colno})", file=err)
                refused += 1
                continue
            try:
                # annotated on the recorded image: pinhole lines for the geometry, and for
                # the dataset's annotations.jsonl (the simulator's convention)
                pinhole = undistort_annotation(Annotation.from_dict(data), camera)
                label = label_from_annotation(pinhole, camera)
            except AnnotationError as exc:
                print(f"{where}: {exc}", file=err)
                refused += 1
                continue
            rel = Path(data["image"])
            image = (src / rel).resolve()
            if src.resolve() not in image.parents or not image.is_file():
                print(f"{where}: no image {rel} inside {src}", file=err)
                refused += 1
                continue
            if cv2.imread(str(image), cv2.IMREAD_COLOR) is None:
                print(f"{where}: {rel} is not an image opencv can read", file=err)
                refused += 1
                continue
            name = f"images/{number:06d}_{rel.name}"
            shutil.copyfile(image, out / name)
            kept.append({**pinhole.to_dict(), "image": name})
            rows.append(
                {
                    "image": name,
                    "heading_deg": f"{label.heading_deg:.4f}",
                    "distance_ratio": f"{label.distance_ratio:.5f}",
                    "run": run or (str(rel.parent) if str(rel.parent) != "." else src.name),
                    "crop": crop,
                    "growth_stage": growth_stage,
                    "roll_deg": f"{label.roll_deg:.4f}",
                    "pitch_deg": f"{label.pitch_deg:.4f}",
                    "source": str(rel),
                }
            )
    if not rows:
        raise DatasetImportError(
            f"none of {annotations}'s annotations could be imported (see above)"
        )
    fd, tmp = tempfile.mkstemp(dir=out, prefix=".labels-", suffix=".csv")
    with os.fdopen(fd, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=IMPORT_COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    # the annotations and the camera travel with the frames: the keypoint family's labels
    # are the annotated row lines in this camera's image (training/keypoint_data.py)
    fd, ann_tmp = tempfile.mkstemp(dir=out, prefix=".annotations-", suffix=".jsonl")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.writelines(json.dumps(a) + "\n" for a in kept)
    camera.save(out / "camera.json")
    Path(ann_tmp).replace(out / "annotations.jsonl")
    Path(tmp).replace(out / "labels.csv")
    return ImportResult(len(rows), refused, len({r["run"] for r in rows}))
