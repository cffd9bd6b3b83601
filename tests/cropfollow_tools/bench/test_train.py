"""`cropfollow bench train`: ms per image for fp32 and bf16 autocast, and their ratio."""

from __future__ import annotations

import pytest

from cropfollow_tools.bench.train import bench_train
from training.model import ModelConfig

TINY = ModelConfig("combined", 32, 24, sigma=True)


@pytest.mark.slow  # builds and times two precisions: ~10 s on two cores
def test_bench_train_returns_both_precisions_and_their_ratio() -> None:
    r = bench_train(TINY, batch_size=4, steps=1, repeats=2)
    assert set(r.per_image) == {"fp32", "bf16"}
    for v in r.per_image.values():
        assert 0.0 < v.min_ms <= v.median_ms <= v.max_ms
    ratio = r.per_image["fp32"].median_ms / r.per_image["bf16"].median_ms
    assert r.fp32_over_bf16 == pytest.approx(ratio)
    assert (r.input_width, r.input_height, r.batch_size) == (32, 24, 4)
    assert r.lines()[-1] == f"fp32 / bf16 median: {ratio:.2f}x"
