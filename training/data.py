"""Labelled frames for training: a folder of images with ``labels.csv``, split by run.

The folder is the simulator's (``cropfollow sim dataset``) or a real field's labelled with
``cropfollow label`` (a ``run`` column groups frames of one drive; without it, every image
prefix before the last ``_`` is a run). Frames are resized and stored as uint8 RGB once,
through ``cropfollow.preprocess`` (the same code the robot runs); normalisation happens per
batch. Train and validation are split by run, never by frame (83/17 as the paper).

Augmentations a field camera calls for, on uint8 batches: per-channel colour gains,
exposure, Gaussian blur, sensor noise, and a horizontal flip that mirrors the labels
(φ → −φ, d → 1 − d).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 — the usual name
from torch import Tensor

from cropfollow.preprocess import InputSpec, resize_rgb

VALIDATION_SHARE = 0.17  # paper: 83% training, 17% validation, split by video


SPLITS = ("", "train", "val")


class DataError(ValueError):
    """A dataset folder that cannot be read; the message says what and where."""


@dataclass(frozen=True)
class LabelRow:
    image: str
    heading_deg: float
    distance_ratio: float
    run: str
    crop: str
    growth_stage: str
    split: str = ""  # "train" / "val" when the dataset fixes its own split, else ""


def read_labels(root: Path) -> list[LabelRow]:
    path = root / "labels.csv"
    if not path.is_file():
        raise DataError(
            f"{root} has no labels.csv (make one with `cropfollow sim dataset` or `cropfollow label`)"
        )
    rows = []
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        need = {"image", "heading_deg", "distance_ratio"}
        if reader.fieldnames is None or not need <= set(reader.fieldnames):
            raise DataError(
                f"{path} needs the columns image, heading_deg, distance_ratio; has {reader.fieldnames}"
            )
        for n, r in enumerate(reader, start=2):
            try:
                heading, ratio = float(r["heading_deg"]), float(r["distance_ratio"])
            except ValueError as exc:
                raise DataError(
                    f"{path}:{n}: heading_deg and distance_ratio must be numbers"
                ) from exc
            if not (math.isfinite(heading) and math.isfinite(ratio)):
                raise DataError(f"{path}:{n}: labels must be finite")
            run = r.get("run") or r["image"].rsplit("_", 1)[0]
            split = r.get("split") or ""
            if split not in SPLITS:
                raise DataError(f"{path}:{n}: split must be train or val (or empty), got {split!r}")
            rows.append(
                LabelRow(
                    r["image"],
                    heading,
                    ratio,
                    run,
                    r.get("crop", ""),
                    r.get("growth_stage", ""),
                    split,
                )
            )
    if not rows:
        raise DataError(f"{path} has no labelled frames")
    if any(r.split for r in rows) and not all(r.split for r in rows):
        raise DataError(f"{path}: the split column is set on some rows only; set it on every row")
    return rows


def split_by_run(
    rows: list[LabelRow], seed: int, validation_share: float = VALIDATION_SHARE
) -> tuple[list[LabelRow], list[LabelRow]]:
    """(train, validation): whole runs go to one side; the share is of runs, by seed.

    A dataset whose labels.csv has a ``split`` column keeps that split instead (a dataset
    grown from another keeps the first one's validation runs, so figures stay comparable).
    """
    if rows and rows[0].split:
        return [r for r in rows if r.split == "train"], [r for r in rows if r.split == "val"]
    runs = sorted({r.run for r in rows})
    order = np.random.default_rng(seed).permutation(len(runs))
    n_val = max(1, round(validation_share * len(runs))) if len(runs) > 1 else 0
    val_runs = {runs[i] for i in order[:n_val]}
    return [r for r in rows if r.run not in val_runs], [r for r in rows if r.run in val_runs]


@dataclass
class FrameSet:
    """Frames in memory: uint8 RGB (N, H, W, 3) and labels."""

    images: np.ndarray
    heading_deg: np.ndarray
    distance_ratio: np.ndarray
    rows: list[LabelRow]

    def __len__(self) -> int:
        return len(self.rows)


def load_frames(root: Path, rows: list[LabelRow], spec: InputSpec) -> FrameSet:
    import cv2

    images = np.empty((len(rows), spec.height, spec.width, 3), np.uint8)
    for i, r in enumerate(rows):
        frame = cv2.imread(str(root / r.image), cv2.IMREAD_COLOR)
        if frame is None:
            raise DataError(f"cannot read image {root / r.image} (listed in labels.csv)")
        images[i] = resize_rgb(frame, spec.width, spec.height)
    return FrameSet(
        images,
        np.array([r.heading_deg for r in rows], np.float32),
        np.array([r.distance_ratio for r in rows], np.float32),
        rows,
    )


def to_input(batch_uint8: Tensor, spec: InputSpec) -> Tensor:
    """(N, H, W, 3) uint8 → (N, 3, H, W) float, normalised as ``cropfollow.preprocess``."""
    return to_input_float(batch_uint8.float(), spec)


def augment(
    batch_uint8: Tensor, heading: Tensor, ratio: Tensor, generator: torch.Generator
) -> tuple[Tensor, Tensor, Tensor]:
    """Field-camera augmentations on a uint8 (N, H, W, 3) batch; returns float [0, 255] images.

    Colour gains ±10% per channel, exposure ×[0.6, 1.5], Gaussian blur (σ up to 1.5 px) on a
    third of the frames, noise std up to 8 grey levels, and a horizontal flip of half of the
    frames with the labels mirrored (φ → −φ, d → 1 − d).
    """
    n = batch_uint8.shape[0]
    x = batch_uint8.float()

    def uniform(lo: float, hi: float, *shape: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=generator)

    x = x * uniform(0.9, 1.1, n, 1, 1, 3) * uniform(0.6, 1.5, n, 1, 1, 1)
    blur = torch.rand(n, generator=generator) < 1 / 3
    if bool(blur.any()):
        sigma = float(uniform(0.5, 1.5, 1))
        k = torch.arange(-3, 4, dtype=torch.float32)
        kernel = torch.exp(-0.5 * (k / sigma) ** 2)
        kernel = kernel / kernel.sum()
        sub = x[blur].permute(0, 3, 1, 2).reshape(-1, 1, x.shape[1], x.shape[2])
        sub = F.conv2d(F.pad(sub, (3, 3, 0, 0), mode="replicate"), kernel.view(1, 1, 1, 7))
        sub = F.conv2d(F.pad(sub, (0, 0, 3, 3), mode="replicate"), kernel.view(1, 1, 7, 1))
        x[blur] = sub.reshape(-1, 3, x.shape[1], x.shape[2]).permute(0, 2, 3, 1)
    x = x + torch.randn(x.shape, generator=generator) * uniform(0.0, 8.0, n, 1, 1, 1)
    flip = torch.rand(n, generator=generator) < 0.5
    x[flip] = x[flip].flip(dims=[2])
    heading = torch.where(flip, -heading, heading)
    ratio = torch.where(flip, 1.0 - ratio, ratio)
    return x.clamp(0, 255), heading, ratio


def to_input_float(batch_float: Tensor, spec: InputSpec) -> Tensor:
    """Like ``to_input`` for augmented float [0, 255] batches."""
    x = batch_float.permute(0, 3, 1, 2) * (1.0 / 255.0)
    mean = torch.tensor(spec.mean_rgb, dtype=x.dtype).view(1, 3, 1, 1)
    std = torch.tensor(spec.std_rgb, dtype=x.dtype).view(1, 3, 1, 1)
    return (x - mean) / std


def merge_datasets(base: Path, added: list[Path], out: Path, seed: int = 0) -> tuple[int, int]:
    """One dataset from several, keeping ``base``'s validation runs as the validation set.

    ``out/labels.csv`` lists every frame with a ``split`` column: base's frames split as
    ``split_by_run(seed)`` splits them (so a model trained on the merge is scored on the same
    frames as one trained on base alone), every added frame ``train``. Images are not copied:
    ``out/d0``, ``out/d1``, … link to the source folders. Returns (train, val) frame counts.
    """
    if out.exists() and any(out.iterdir()):
        raise DataError(f"{out} exists and is not empty; give a new folder")
    sources = [base, *added]
    tables = []
    for src in sources:
        read_labels(src)  # refuse a broken source before writing anything
        with (src / "labels.csv").open(newline="", encoding="utf-8") as f:
            tables.append(list(csv.DictReader(f)))
    _, val = split_by_run(read_labels(base), seed)
    val_images = {r.image for r in val}
    out.mkdir(parents=True, exist_ok=True)
    columns: list[str] = []
    for table in tables:
        columns += [c for c in table[0] if c not in columns and c != "split"]
    columns.append("split")
    counts = {"train": 0, "val": 0}
    with (out / "labels.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        for k, (src, table) in enumerate(zip(sources, tables, strict=True)):
            (out / f"d{k}").symlink_to(src.resolve(), target_is_directory=True)
            for r in table:
                split = "val" if k == 0 and r["image"] in val_images else "train"
                counts[split] += 1
                run = r.get("run") or r["image"].rsplit("_", 1)[0]
                writer.writerow(
                    {**r, "image": f"d{k}/{r['image']}", "run": f"d{k}:{run}", "split": split}
                )
    return counts["train"], counts["val"]
