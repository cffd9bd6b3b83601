"""How well the LiDAR baseline's row fit sees the rows: the fit against the truth at random
poses in a scenario's field, with and without the estimator's prior, and its time per scan."""

from __future__ import annotations

import math
import time

import numpy as np

from robot_agent.lidar_rows import RowPrior, fit_rows
from sim.scenario import Scenario
from sim.sensors import LIDAR_FORWARD_M
from sim.world import SimWorld

PRIOR_HEADING_SIGMA_DEG = 3.0  # a prior as good as a tracking EKF's
PRIOR_OFFSET_SIGMA_M = 0.04


def lidar_check(scenario: Scenario, count: int = 40, seed: int = 0) -> list[str]:
    world = SimWorld(scenario, render_frames=False, lidar=True, interventions=False)
    f = world.field
    width = scenario.crop.row_spacing_m
    lines = [
        f"lidar check: {scenario.name}, {count} poses (d 0.3–0.7, heading ±15°), body-centre "
        "truth; mean L1 error, failures (no fit), median ms per fit"
    ]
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
        e = np.asarray(errs) if errs else np.full((1, 2), np.nan)
        lines.append(
            f"{'with' if use_prior else 'without'} prior: heading {e[:, 0].mean():.2f}°, d "
            f"{e[:, 1].mean():.3f}; {fails} of {count} failed; {np.median(ms):.1f} ms per fit"
        )
    return lines
