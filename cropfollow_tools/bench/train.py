"""`cropfollow bench train`: training-step speed on this machine, fp32 against bf16 autocast,
the same model and batch."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from training.model import ModelConfig, PerceptionModel
from training.train import cpu_has_bf16, loss_fn


def _step(model: PerceptionModel, opt: torch.optim.Optimizer, x, h, d, bf16: bool) -> None:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        mean, log_sigma = model.normalised(x)
    loss = loss_fn(mean.float(), None if log_sigma is None else log_sigma.float(), h, d)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


@dataclass(frozen=True)
class StepTime:
    median_ms: float  # per image, over repeats
    min_ms: float
    max_ms: float


@dataclass(frozen=True)
class TrainBench:
    variant: str
    input_width: int
    input_height: int
    batch_size: int
    steps: int
    repeats: int
    threads: int
    bf16_native: bool  # AVX512-BF16/AMX; else bf16 is emulated and slower
    per_image: dict[str, StepTime]  # "fp32", "bf16"

    @property
    def fp32_over_bf16(self) -> float:
        return self.per_image["fp32"].median_ms / self.per_image["bf16"].median_ms

    def lines(self) -> list[str]:
        return [
            f"bench train: {self.variant} model, input {self.input_width}x{self.input_height}, "
            f"batch {self.batch_size}, {self.steps} steps x {self.repeats} repeats, {self.threads} "
            f"threads; bf16 {'native (AVX512-BF16/AMX)' if self.bf16_native else 'EMULATED on this CPU'}",
            *(
                f"{name}: median {v.median_ms:.1f} ms/image (min {v.min_ms:.1f}, max {v.max_ms:.1f})"
                for name, v in self.per_image.items()
            ),
            f"fp32 / bf16 median: {self.fp32_over_bf16:.2f}x",
        ]


def bench_train(
    config: ModelConfig, batch_size: int = 32, steps: int = 3, repeats: int = 5
) -> TrainBench:
    """Median and spread of ms per image for one training step, fp32 and bf16 interleaved
    (so both see the same machine load), and their ratio."""
    if batch_size < 1 or steps < 1 or repeats < 1:
        raise ValueError("--batch-size, --steps and --repeats must be at least 1")
    torch.manual_seed(0)
    model = PerceptionModel(config)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    x = torch.randn(batch_size, 3, config.input_height, config.input_width)
    h = torch.zeros(batch_size)
    d = torch.full((batch_size,), 0.5)
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for name in times:  # warm-up: oneDNN picks its kernels on the first call
        _step(model, opt, x, h, d, name == "bf16")
    for _ in range(repeats):
        for name in times:
            t0 = time.perf_counter()
            for _ in range(steps):
                _step(model, opt, x, h, d, name == "bf16")
            times[name].append((time.perf_counter() - t0) / steps / batch_size * 1e3)
    per_image = {
        name: StepTime(float(np.median(v)), float(np.min(v)), float(np.max(v)))
        for name, v in times.items()
    }
    return TrainBench(
        config.variant,
        config.input_width,
        config.input_height,
        batch_size,
        steps,
        repeats,
        torch.get_num_threads(),
        cpu_has_bf16(),
        per_image,
    )
