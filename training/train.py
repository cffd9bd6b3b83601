"""The training recipe (paper, "Perception Model" and "Offline Evaluation"), resumable.

Defaults are the paper's: L2 loss, Adam, learning rate 1e-4 dropped ×0.1 at epochs 40 and 45
of 50 (milestones scale with ``epochs``), all layers trained. With ``sigma`` the loss is the
heteroscedastic Gaussian negative log-likelihood ½((y − μ)/σ)² + log σ on normalised targets.

A run folder holds ``config.json``, ``checkpoint.pt`` (model, optimiser, scheduler, epoch,
config and metrics: enough to resume or export), ``best.pt`` (lowest validation error) and
``history.jsonl``. Under ``torchrun`` (WORLD_SIZE > 1) it trains with
DistributedDataParallel on the gloo backend; rank 0 writes.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from cropfollow.preprocess import InputSpec
from training.data import (
    FrameSet,
    LabelRow,
    augment,
    load_frames,
    read_labels,
    split_by_run,
    to_input,
    to_input_float,
)
from training.model import ModelConfig, PerceptionModel, load_imagenet_trunk, normalise_targets

PAPER_EPOCHS = 50  # paper: 50 epochs
PAPER_MILESTONES = (40, 45)  # paper: lr ×0.1 at epochs 40 and 45
PAPER_LR = 1e-4  # paper: Adam, 1e-4
PRECISIONS = ("auto", "fp32", "bf16")


def cpu_has_bf16() -> bool:
    """True where oneDNN runs bf16 natively (AVX512-BF16 or AMX): faster training on this
    project's CPU (`cropfollow bench train` measures by how much); elsewhere bf16 is
    emulated and slower."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def precision_uses_bf16(precision: str) -> bool:
    """Whether a ``--precision`` trains in bf16 autocast on this CPU."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return cpu_has_bf16() if precision == "auto" else precision == "bf16"


@dataclass(frozen=True)
class TrainConfig:
    data: str
    out: str
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = PAPER_EPOCHS
    batch_size: int = 32
    lr: float = PAPER_LR
    seed: int = 0
    init: str | None = None
    max_images: int | None = None
    subsample: str = "frames"  # how max_images thins the training set: "frames" or "runs"
    crops: tuple[str, ...] | None = None  # train (and validate) on these crops only
    stages: tuple[str, ...] | None = None  # ... and these growth stages only
    init_checkpoint: str | None = None  # fine-tune: start from a CropFollow checkpoint's weights
    augment: bool = True
    # fine-tuning: batch norms keep the statistics they start with (eval mode) while the rest
    # trains; on a few hundred frames their running statistics would otherwise follow a few
    # augmented batches away from what the network was trained with
    freeze_batch_norm: bool = False
    threads: int | None = None
    # each epoch trains on exactly this many frames, drawn from as many fresh shuffles as that
    # needs (the last one cut short), before it validates: a model on a few frames trains as
    # long as one on many without spending most of its time validating, and a budget of
    # frame-passes is met exactly (the studies'). None: each frame once an epoch
    frames_per_epoch: int | None = None
    precision: str = "auto"  # "fp32", "bf16" (CPU autocast) or "auto": bf16 where the CPU has it

    def uses_bf16(self) -> bool:
        return precision_uses_bf16(self.precision)

    def milestones(self) -> list[int]:
        return sorted({max(1, round(m * self.epochs / PAPER_EPOCHS)) for m in PAPER_MILESTONES})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["model"] = ModelConfig(**d["model"])
        for key in ("crops", "stages"):
            if d.get(key) is not None:
                d[key] = tuple(d[key])
        return cls(**d)


def loss_fn(mean: Tensor, log_sigma: Tensor | None, heading: Tensor, ratio: Tensor) -> Tensor:
    """L2 on normalised targets, or the Gaussian NLL when the model predicts log σ."""
    target = normalise_targets(heading, ratio)
    if log_sigma is None:
        return torch.mean((mean - target) ** 2)
    log_sigma = log_sigma.clamp(-7.0, 5.0)
    return torch.mean(0.5 * ((target - mean) * torch.exp(-log_sigma)) ** 2 + log_sigma)


class _Normalised(nn.Module):
    """The model's normalised outputs as its forward, so DistributedDataParallel sees the call."""

    def __init__(self, model: PerceptionModel) -> None:
        super().__init__()
        self.inner = model

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        return self.inner.normalised(x)


@torch.no_grad()
def predict(
    model: PerceptionModel, frames: FrameSet, spec: InputSpec, batch_size: int = 64
) -> dict[str, np.ndarray]:
    """Physical-unit predictions for every frame (eval mode)."""
    was = model.training
    model.eval()
    outs: list[list[np.ndarray]] = []
    for a in range(0, len(frames), batch_size):
        x = to_input(torch.from_numpy(frames.images[a : a + batch_size]), spec)
        outs.append([o.numpy() for o in model(x)])
    model.train(was)
    cols = list(zip(*outs, strict=True))
    names = model.output_names()
    return {n: np.concatenate(c) for n, c in zip(names, cols, strict=True)}


def l1(pred: dict[str, np.ndarray], frames: FrameSet) -> dict[str, float]:
    return {
        "heading_l1_deg": float(np.mean(np.abs(pred["heading_deg"] - frames.heading_deg))),
        "distance_l1": float(np.mean(np.abs(pred["distance_ratio"] - frames.distance_ratio))),
    }


def _wanted(row: LabelRow, config: TrainConfig) -> bool:
    return (config.crops is None or row.crop in config.crops) and (
        config.stages is None or row.growth_stage in config.stages
    )


def select_rows(rows: list[LabelRow], config: TrainConfig) -> list[LabelRow]:
    """The training frames a config asks for: filtered by crop and stage, then thinned to
    ``max_images`` either by frames (a random subset) or by runs (whole runs, at random,
    until the count is reached) — the paper's two sub-sampling schemes."""
    rows = [r for r in rows if _wanted(r, config)]
    if config.max_images is None or len(rows) <= config.max_images:
        return rows
    rng = np.random.default_rng(config.seed)
    if config.subsample == "runs":
        runs = sorted({r.run for r in rows})
        chosen: list[LabelRow] = []
        for i in rng.permutation(len(runs)):
            chosen += [r for r in rows if r.run == runs[i]]
            if len(chosen) >= config.max_images:
                break
        return chosen[: config.max_images]
    if config.subsample != "frames":
        raise ValueError(f"subsample must be frames or runs, got {config.subsample!r}")
    pick = rng.choice(len(rows), config.max_images, replace=False)
    return [rows[i] for i in sorted(pick)]


def epoch_order(
    n: int, seed: int, epoch: int, passes: int = 1, frames: int | None = None
) -> NDArray[np.int64]:
    """The frames of one epoch in training order: ``passes`` shuffles of 0..n-1 (the first is
    the one a one-pass epoch has always used, so runs keep their numbers), or with ``frames``
    the first ``frames`` of as many shuffles as that takes."""
    if frames is not None:
        if frames < 1:
            raise ValueError(f"frames_per_epoch must be at least 1, got {frames}")
        return epoch_order(n, seed, epoch, -(-frames // n))[:frames]
    if passes < 1:
        raise ValueError(f"passes_per_epoch must be at least 1, got {passes}")
    return np.concatenate(
        [
            torch.randperm(
                n, generator=torch.Generator().manual_seed(seed * 1000 + epoch + 7919 * p)
            ).numpy()
            for p in range(passes)
        ]
    )


def _rank() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def validation_score(val: dict[str, float]) -> float:
    """What best.pt is chosen by, for either family: heading L1 / 10° + d L1 / 0.1."""
    return val["heading_l1_deg"] / 10.0 + val["distance_l1"] / 0.1


def save_epoch(out: Path, state: dict[str, Any], score: float, best: float) -> float:
    """Write an epoch's ``state``: checkpoint.pt (replaced whole), best.pt when ``score``
    beats ``best``, a line of history.jsonl (``state["metrics"]``). Returns the new best."""
    torch.save(state, out / "checkpoint.pt.partial")
    (out / "checkpoint.pt.partial").replace(out / "checkpoint.pt")
    if score < best:
        best = score
        torch.save(state, out / "best.pt")
    with (out / "history.jsonl").open("a") as f:
        f.write(json.dumps(state["metrics"]) + "\n")
    return best


def train(config: TrainConfig, resume: bool = False, log: Any = None) -> dict[str, Any]:
    """Train per ``config``; returns the final metrics. Writes the run folder."""
    from tqdm import tqdm

    rank, world = _rank()
    out = Path(config.out)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    if ckpt_path.exists() and not resume:
        raise FileExistsError(
            f"{out} already holds a training run; pass --resume to continue it or choose a new --out"
        )
    if world > 1:
        import torch.distributed as dist

        dist.init_process_group("gloo")
    torch.manual_seed(config.seed + rank)
    np.random.seed(config.seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    spec = InputSpec(config.model.input_width, config.model.input_height)
    root = Path(config.data)
    rows = read_labels(root)
    train_rows, val_rows = split_by_run(rows, config.seed)
    train_rows = select_rows(train_rows, config)
    split_val_runs = sorted({r.run for r in val_rows})  # recorded whole, for evaluation
    val_rows = [r for r in val_rows if _wanted(r, config)] or val_rows
    if not train_rows:
        raise ValueError(
            f"no training frames in {root} match crops={config.crops} stages={config.stages}"
        )
    train_set = load_frames(root, train_rows, spec)
    val_set = load_frames(root, val_rows, spec) if val_rows else train_set
    model = PerceptionModel(config.model)
    if config.init:
        load_imagenet_trunk(model, config.init)
    if config.init_checkpoint:
        donor, donor_config, _ = load_checkpoint(config.init_checkpoint)
        if donor_config.model != config.model:
            raise ValueError(
                f"{config.init_checkpoint} holds {donor_config.model}, not {config.model}"
            )
        model.load_state_dict(donor.state_dict())
    bf16 = config.uses_bf16()
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(
        optimiser, milestones=config.milestones(), gamma=0.1
    )
    start_epoch, best = 0, math.inf
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        saved = TrainConfig.from_dict(state["config"])
        if saved.model != config.model:
            raise ValueError(f"cannot resume {out}: it trains {saved.model}, not {config.model}")
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, best = state["epoch"], state.get("best", math.inf)
    if rank == 0:
        (out / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    net: nn.Module = _Normalised(model)
    if world > 1:
        net = nn.parallel.DistributedDataParallel(net)
    gen = torch.Generator().manual_seed(config.seed * 7919 + rank)
    metrics: dict[str, Any] = {}
    n = len(train_set)
    for epoch in range(start_epoch, config.epochs):
        model.train()
        if config.freeze_batch_norm:
            for m in model.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        order = epoch_order(n, config.seed, epoch, frames=config.frames_per_epoch)
        order = order[rank::world]
        steps = max(1, len(order) // config.batch_size)
        total, started = 0.0, time.perf_counter()
        bar = tqdm(
            range(steps),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=None if rank == 0 else True,
            file=sys.stderr,
        )
        for step in bar:
            idx = np.sort(order[step * config.batch_size : (step + 1) * config.batch_size])
            imgs = torch.from_numpy(train_set.images[idx])
            heading = torch.from_numpy(train_set.heading_deg[idx])
            ratio = torch.from_numpy(train_set.distance_ratio[idx])
            if config.augment:
                imgs_f, heading, ratio = augment(imgs, heading, ratio, gen)
                x = to_input_float(imgs_f, spec)
            else:
                x = to_input(imgs, spec)
            # bf16 autocast runs the convolutions in bf16 with fp32 weights; the loss is fp32
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                mean, log_sigma = net(x)
            mean = mean.float()
            log_sigma = None if log_sigma is None else log_sigma.float()
            loss = loss_fn(mean, log_sigma, heading, ratio)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach())
            bar.set_postfix(loss=f"{total / (step + 1):.4f}")
        scheduler.step()
        if rank != 0:
            continue
        val = l1(predict(model, val_set, spec), val_set)
        metrics = {
            "epoch": epoch + 1,
            "train_loss": total / steps,
            "lr": optimiser.param_groups[0]["lr"],
            "seconds": time.perf_counter() - started,
            **{f"val_{k}": v for k, v in val.items()},
            "train_images": n,
            "frames_trained": steps * config.batch_size * world,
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
            "val_runs": split_val_runs,
        }
        best = save_epoch(out, state, score, best)
        if log:
            log(metrics)
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    return metrics


def load_checkpoint(path: str | Path) -> tuple[PerceptionModel, TrainConfig, dict[str, Any]]:
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise ValueError(f"{path} is not a CropFollow training checkpoint")
    config = TrainConfig.from_dict(state["config"])
    model = PerceptionModel(config.model)
    model.load_state_dict(state["model"])
    model.eval()
    return model, config, state
