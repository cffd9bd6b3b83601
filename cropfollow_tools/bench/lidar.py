"""`cropfollow bench lidar`: how well the LiDAR baseline's row fit sees the rows — the fit
against the truth at random poses in a scenario's field, with and without the estimator's
prior, and its time per scan."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from robot_agent.lidar_rows import LIDAR_FORWARD_M, RowPrior, fit_rows
from sim.scenario import Scenario
from sim.world import SimWorld

PRIOR_HEADING_SIGMA_DEG = 3.0  # a prior as good as a tracking EKF's
PRIOR_OFFSET_SIGMA_M = 0.04


@dataclass(frozen=True)
class LidarFit:
    with_prior: bool
    heading_l1_deg: float  # mean |fit − truth| over the fits that succeeded (NaN: none did)
    distance_ratio_l1: float
    failures: int  # poses where no fit was found
    ms_median: float  # per fit


@dataclass(frozen=True)
class LidarBench:
    scenario: str
    count: int  # poses
    fits: list[LidarFit]  # without, then with the prior

    def lines(self) -> list[str]:
        return [
            f"lidar check: {self.scenario}, {self.count} poses (d 0.3–0.7, heading ±15°), "
            "body-centre truth; mean L1 error, failures (no fit), median ms per fit",
            *(
                f"{'with' if f.with_prior else 'without'} prior: heading {f.heading_l1_deg:.2f}°, "
                f"d {f.distance_ratio_l1:.3f}; {f.failures} of {self.count} failed; "
                f"{f.ms_median:.1f} ms per fit"
                for f in self.fits
            ),
        ]


def bench_lidar(scenario: Scenario, count: int = 40, seed: int = 0) -> LidarBench:
    if count < 1:
        raise ValueError("--count must be at least 1")
    world = SimWorld(scenario, render_frames=False, lidar=True, interventions=False)
    f = world.field
    width = scenario.crop.row_spacing_m
    fits = []
    for use_prior in (False, True):
        rng = np.random.default_rng(seed)
        errs, fails, ms = [], 0, []
        for k in range(count):
            s = 2.0 + k * (f.row_end_m - 4.0) / count
            d, h = rng.uniform(0.3, 0.7), rng.uniform(-15.0, 15.0)
            left, right = float(f.row_offset(f.left_row, s)), float(f.row_offset(f.right_row, s))
            e = left - d * (left - right)
            x, y, hh = f.centre.at(s)
            world.place_body(
                float(x - e * math.sin(hh)),
                float(y + e * math.cos(hh)),
                float(hh) + math.radians(h),
            )
            scan = world.scan()
            prior = (
                RowPrior(
                    h + rng.normal(0, PRIOR_HEADING_SIGMA_DEG),
                    d * width + rng.normal(0, PRIOR_OFFSET_SIGMA_M),
                )
                if use_prior
                else None
            )
            t0 = time.perf_counter()
            fit = fit_rows(scan, width, LIDAR_FORWARD_M, prior)
            ms.append((time.perf_counter() - t0) * 1e3)
            if fit is None:
                fails += 1
                continue
            errs.append((abs(fit.heading_deg - h), abs(fit.distance_ratio - d)))
        err = np.asarray(errs) if errs else np.full((1, 2), np.nan)
        fits.append(
            LidarFit(
                use_prior,
                float(err[:, 0].mean()),
                float(err[:, 1].mean()),
                fails,
                float(np.median(ms)),
            )
        )
    return LidarBench(scenario.name, count, fits)
