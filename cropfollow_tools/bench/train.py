"""Training-step speed on this machine: fp32 against bf16 autocast, the same model and batch."""

from __future__ import annotations

import time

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


def bench_train(
    config: ModelConfig, batch_size: int = 32, steps: int = 3, repeats: int = 5
) -> list[str]:
    """Median and spread of ms per image for one training step, fp32 and bf16 interleaved
    (so both see the same machine load), and their ratio."""
    torch.manual_seed(0)
    model = PerceptionModel(config)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    x = torch.randn(batch_size, 3, config.input_height, config.input_width)
    h = torch.zeros(batch_size)
    d = torch.full((batch_size,), 0.5)
    native = cpu_has_bf16()
    lines = [
        f"bench train: {config.variant} model, input {config.input_width}x{config.input_height}, "
        f"batch {batch_size}, {steps} steps x {repeats} repeats, {torch.get_num_threads()} "
        f"threads; bf16 {'native (AVX512-BF16/AMX)' if native else 'EMULATED on this CPU'}"
    ]
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for name in times:  # warm-up: oneDNN picks its kernels on the first call
        _step(model, opt, x, h, d, name == "bf16")
    for _ in range(repeats):
        for name in times:
            t0 = time.perf_counter()
            for _ in range(steps):
                _step(model, opt, x, h, d, name == "bf16")
            times[name].append((time.perf_counter() - t0) / steps / batch_size * 1e3)
    for name, v in times.items():
        a = np.asarray(v)
        lines.append(
            f"{name}: median {np.median(a):.1f} ms/image (min {a.min():.1f}, max {a.max():.1f})"
        )
    ratio = np.median(times["fp32"]) / np.median(times["bf16"])
    lines.append(f"fp32 / bf16 median: {ratio:.2f}x")
    return lines
