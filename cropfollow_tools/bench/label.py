"""`cropfollow bench label`: labelling throughput on one core, per annotation."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cropfollow.annotation_synth import synthesize
from cropfollow.camera import Camera
from cropfollow.rows import label_from_annotation

NOISE_PX = 1.0  # the endpoint noise `cropfollow gt check` uses by default


@dataclass(frozen=True)
class LabelBench:
    count: int  # annotations per repeat
    repeats: int
    us_median: float  # µs per annotation, over repeats
    us_min: float
    us_max: float

    @property
    def per_second(self) -> float:
        return 1e6 / self.us_median

    def lines(self) -> list[str]:
        return [
            f"bench label: {self.count} annotations x {self.repeats} repeats; per annotation "
            f"median {self.us_median:.1f} µs (min {self.us_min:.1f}, max {self.us_max:.1f}); "
            f"{self.per_second:,.0f} annotations/s on one core"
        ]


def bench_label(count: int = 500, repeats: int = 7) -> LabelBench:
    if count < 1 or repeats < 1:
        raise ValueError("--count and --repeats must be at least 1")
    camera = Camera.default()
    data = [d for _, d in synthesize(camera, count, NOISE_PX, 0)]
    per_us = []
    for _ in range(repeats):
        start = time.perf_counter()
        for d in data:
            label_from_annotation(d, camera)
        per_us.append((time.perf_counter() - start) / len(data) * 1e6)
    v = np.asarray(per_us)
    return LabelBench(len(data), repeats, float(np.median(v)), float(v.min()), float(v.max()))
