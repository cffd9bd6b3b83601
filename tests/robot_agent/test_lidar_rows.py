"""LiDAR row fit: synthetic rows in, pose out; clutter inside the lane; no rows → None."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.hardware import LidarScan
from robot_agent.lidar_rows import RowPrior, fit_rows

W = 0.76


def _scan(points: np.ndarray) -> LidarScan:
    """A scan whose beams hit exactly ``points`` (robot frame, scanner at the origin)."""
    step = math.radians(0.25)
    angles = np.arctan2(points[:, 1], points[:, 0])
    ranges = np.full(1081, np.inf)
    idx = np.round((angles + math.radians(135.0)) / step).astype(int)
    ok = (idx >= 0) & (idx < 1081)
    r = np.hypot(points[:, 0], points[:, 1])
    for i, rr in zip(idx[ok], r[ok], strict=True):
        ranges[i] = min(ranges[i], rr)
    # the scan's own angles: re-place each point on its beam so angles are exact
    return LidarScan(0.0, -math.radians(135.0), step, 10.0, ranges)


def _rows(heading_deg: float, d_left: float, rng: np.random.Generator, spacing=0.15) -> np.ndarray:
    psi = -math.radians(heading_deg)  # row direction in the robot frame
    along = np.arange(-0.2, 2.0, spacing)
    pts = []
    for offset in (d_left, -(W - d_left)):
        base = np.stack([along * math.cos(psi), along * math.sin(psi)], 1)
        normal = np.array([-math.sin(psi), math.cos(psi)])
        p = base + offset * normal + rng.normal(0, 0.01, base.shape)
        pts.append(p)
    return np.concatenate(pts)


@pytest.mark.parametrize(("heading", "d_left"), [(0.0, 0.38), (8.0, 0.30), (-12.0, 0.45)])
def test_fit_recovers_heading_and_ratio(heading: float, d_left: float) -> None:
    rng = np.random.default_rng(1)
    fit = fit_rows(_scan(_rows(heading, d_left, rng)), W)
    assert fit is not None
    assert fit.heading_deg == pytest.approx(heading, abs=1.5)
    assert fit.distance_ratio == pytest.approx(d_left / W, abs=0.03)
    assert fit.inliers_left >= 3 and fit.inliers_right >= 3


def test_leaves_inside_the_lane_do_not_pull_the_rows() -> None:
    rng = np.random.default_rng(2)
    rows = _rows(5.0, 0.38, rng)
    leaves = np.column_stack([rng.uniform(0.3, 1.8, 25), rng.uniform(-0.2, 0.2, 25)])
    fit = fit_rows(_scan(np.concatenate([rows, leaves])), W, prior=RowPrior(4.0, 0.37))
    assert fit is not None and fit.heading_deg == pytest.approx(5.0, abs=2.0)
    assert fit.distance_ratio == pytest.approx(0.5, abs=0.05)


def test_no_rows_in_the_scan_plane_gives_nothing() -> None:
    empty = LidarScan(0.0, -math.radians(135.0), math.radians(0.25), 10.0, np.full(1081, np.inf))
    assert fit_rows(empty, W) is None
    rng = np.random.default_rng(3)
    one_row = _rows(0.0, 0.38, rng)[:15]  # only the left row's stalks
    assert fit_rows(_scan(one_row), W) is None
