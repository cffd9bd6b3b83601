"""Training the keypoint family: the regression recipe's data, split, augmentation and run
folder, with the keypoint loss (``training.keypoint_model``) and validation on φ and d decoded
by geometry with each frame's own camera and attitude (``cropfollow.keypoints``).

A run folder holds ``config.json`` (with ``"family": "keypoints"``), ``checkpoint.pt``,
``best.pt`` (lowest validation score, as the regression family's: heading L1 / 10° + d L1 / 0.1)
and ``history.jsonl``. ``--init-checkpoint`` takes a keypoint checkpoint (continue) or a
``combined`` regression checkpoint (its trunk and head start this model, e.g. the one
``cropfollow model recover`` makes of the shipped package).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cropfollow.keypoints import KeypointError, decode, mirror_keypoints
from cropfollow.preprocess import InputSpec
from training.data import (
    FrameSet,
    augment,
    load_frames,
    read_labels,
    split_by_run,
    to_input,
    to_input_float,
)
from training.keypoint_data import KeypointTargets, read_keypoint_targets
from training.keypoint_model import (
    KeypointConfig,
    KeypointModel,
    keypoint_loss,
    load_trunk_from_regression,
)
from training.train import (
    PAPER_LR,
    epoch_order,
    precision_uses_bf16,
    save_epoch,
    validation_score,
)

FAMILY = "keypoints"
# A frame whose keypoints do not decode (rows on the wrong side of the camera) counts with
# this error in the validation means, so a model cannot score well by failing hard frames:
# the median baseline's typical error on our data (models/README.md: 10° and 0.14 mean L1).
FAILED_HEADING_L1_DEG = 10.0
FAILED_DISTANCE_L1 = 0.14


@dataclass(frozen=True)
class KeypointTrainConfig:
    data: str
    out: str
    model: KeypointConfig = field(default_factory=KeypointConfig)
    epochs: int = 6
    batch_size: int = 32
    lr: float = PAPER_LR
    seed: int = 0
    init_checkpoint: str | None = None
    max_images: int | None = None
    augment: bool = True
    threads: int | None = None
    precision: str = "auto"
    family: str = FAMILY

    def uses_bf16(self) -> bool:
        return precision_uses_bf16(self.precision)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> KeypointTrainConfig:
        d = dict(d)
        d["model"] = KeypointConfig(**d["model"])
        return cls(**d)


@torch.no_grad()
def predict_keypoints(
    model: KeypointModel, frames: FrameSet, spec: InputSpec, batch_size: int = 64
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) keypoints and (N, 6) σ in input pixels (eval mode)."""
    was = model.training
    model.eval()
    means, sigmas = [], []
    for a in range(0, len(frames), batch_size):
        x = to_input(torch.from_numpy(frames.images[a : a + batch_size]), spec)
        m, s = model.decode_logits(*model.logits(x))
        means.append(m.numpy())
        sigmas.append(s.numpy())
    model.train(was)
    return np.concatenate(means), np.concatenate(sigmas)


def decode_all(
    points: np.ndarray, targets: KeypointTargets
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """φ (°), d and a decoded mask for every frame's predicted keypoints."""
    n = len(points)
    heading, ratio, ok = np.zeros(n), np.full(n, 0.5), np.zeros(n, bool)
    for i in range(n):
        try:
            r = decode(points[i], targets.cameras[i], targets.down[i])
        except KeypointError:
            continue
        heading[i], ratio[i], ok[i] = r.heading_deg, r.distance_ratio, True
    return heading, ratio, ok


def decoded_l1(points: np.ndarray, targets: KeypointTargets, frames: FrameSet) -> dict[str, float]:
    heading, ratio, ok = decode_all(points, targets)
    eh = np.where(ok, np.abs(heading - frames.heading_deg), FAILED_HEADING_L1_DEG)
    ed = np.where(ok, np.abs(ratio - frames.distance_ratio), FAILED_DISTANCE_L1)
    good = targets.valid.all(axis=1)
    kp_err = np.abs(points - targets.points_px)[good]
    return {
        "heading_l1_deg": float(eh.mean()),
        "distance_l1": float(ed.mean()),
        "decode_failures": int((~ok).sum()),
        "keypoint_l1_px": float(kp_err.mean()) if len(kp_err) else math.nan,
    }


def train_keypoints(
    config: KeypointTrainConfig, resume: bool = False, log: Any = None
) -> dict[str, Any]:
    """Train per ``config``; returns the last epoch's metrics. Writes the run folder."""
    from tqdm import tqdm

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise FileExistsError(
            f"{out} already holds a training run; pass --resume to continue it or choose a new --out"
        )
    torch.manual_seed(config.seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    w, h = config.model.input_width, config.model.input_height
    spec = InputSpec(w, h)
    root = Path(config.data)
    train_rows, val_rows = split_by_run(read_labels(root), config.seed)
    if config.max_images is not None and len(train_rows) > config.max_images:
        pick = np.random.default_rng(config.seed).choice(
            len(train_rows), config.max_images, replace=False
        )
        train_rows = [train_rows[i] for i in sorted(pick)]
    val_rows = val_rows or train_rows
    train_t = read_keypoint_targets(root, train_rows, w, h)
    val_t = read_keypoint_targets(root, val_rows, w, h)
    train_set = load_frames(root, train_rows, spec)
    val_set = load_frames(root, val_rows, spec)
    model = KeypointModel(config.model)
    if config.init_checkpoint:
        state = torch.load(config.init_checkpoint, map_location="cpu", weights_only=False)
        if not isinstance(state, dict) or "model" not in state:
            raise ValueError(f"{config.init_checkpoint} is not a CropFollow training checkpoint")
        if state.get("config", {}).get("family") == FAMILY:
            model.load_state_dict(state["model"])
        else:
            load_trunk_from_regression(model, state["model"])
    bf16 = config.uses_bf16()
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    # the paper's schedule shape: ×0.1 for the last fifth of the epochs
    scheduler = torch.optim.lr_scheduler.MultiStepLR(
        optimiser, milestones=[max(1, round(0.8 * config.epochs))], gamma=0.1
    )
    start_epoch, best = 0, math.inf
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, best = state["epoch"], state.get("best", math.inf)
    (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    gen = torch.Generator().manual_seed(config.seed * 7919)
    targets = torch.from_numpy(train_t.points_px)
    valid = torch.from_numpy(train_t.valid)
    metrics: dict[str, Any] = {}
    n = len(train_set)
    for epoch in range(start_epoch, config.epochs):
        model.train()
        order = epoch_order(n, config.seed, epoch)
        steps = max(1, len(order) // config.batch_size)
        total, started = 0.0, time.perf_counter()
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{config.epochs}", file=sys.stderr)
        for step in bar:
            idx = np.sort(order[step * config.batch_size : (step + 1) * config.batch_size])
            imgs = torch.from_numpy(train_set.images[idx])
            tgt, ok = targets[idx].clone(), valid[idx].clone()
            if config.augment:
                # the shared augmentation flips half the frames and mirrors φ: a marker φ of
                # 1 comes back −1 on exactly the flipped ones, whose keypoints mirror too
                ones = torch.ones(len(idx))
                imgs_f, marker, _ = augment(imgs, ones, 0.5 * ones, gen)
                flip = (marker < 0).numpy()
                if flip.any():
                    tgt[flip] = torch.from_numpy(
                        mirror_keypoints(tgt[flip].numpy(), w).astype(np.float32)
                    )
                    ok[flip] = ok[flip][:, [0, 1, 4, 5, 2, 3]]
                x = to_input_float(imgs_f, spec)
            else:
                x = to_input(imgs, spec)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                xl, yl = model.logits(x)
            loss = keypoint_loss(model, xl.float(), yl.float(), tgt, ok)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach())
            bar.set_postfix(loss=f"{total / (step + 1):.4f}")
        scheduler.step()
        points, _ = predict_keypoints(model, val_set, spec)
        val = decoded_l1(points, val_t, val_set)
        metrics = {
            "epoch": epoch + 1,
            "train_loss": total / steps,
            "lr": optimiser.param_groups[0]["lr"],
            "seconds": time.perf_counter() - started,
            **{f"val_{k}": v for k, v in val.items()},
            "train_images": n,
            "val_images": len(val_set),
        }
        score = validation_score(val)
        state = {
            "model": model.state_dict(),
            "optimiser": optimiser.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epoch": epoch + 1,
            "config": config.to_dict(),
            "metrics": metrics,
            "best": min(best, score),
            "val_runs": sorted({r.run for r in val_rows}),
        }
        best = save_epoch(out, state, score, best)
        if log:
            log(metrics)
    return metrics


def load_keypoint_checkpoint(
    path: str | Path,
) -> tuple[KeypointModel, KeypointTrainConfig, dict[str, Any]]:
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("config", {}).get("family") != FAMILY:
        raise ValueError(f"{path} is not a keypoint-family training checkpoint")
    config = KeypointTrainConfig.from_dict(state["config"])
    model = KeypointModel(config.model)
    model.load_state_dict(state["model"])
    model.eval()
    return model, config, state


def is_keypoint_checkpoint(path: str | Path) -> bool:
    state = torch.load(path, map_location="cpu", weights_only=False)
    return isinstance(state, dict) and state.get("config", {}).get("family") == FAMILY
