"""The LiDAR baseline's row perception (Velasquez et al. 2021, after Higuti et al. 2019): scan
points in the robot frame → robust fit of the left and right rows as two parallel lines →
(dL, dR, φ) → the same EKF and MPC as CropFollow.

Model: y = a_L + b x (left row), y = a_R + b x (right row), one slope b because rows are
parallel. The fit is robust in two stages: a Hough-like vote over slopes, where each slope
projects the points onto the rows' normal (u = y − b x) and the best pair of bins one lane
width apart wins; then least squares on the inliers of that pair, repeated once with the
refined lines. The row direction in the robot frame is ψ = atan b, so φ = −ψ, and the
perpendicular distances are dL = a_L / √(1 + b²), dR = −a_R / √(1 + b²).

It lives in robot_agent because it runs on the robot, from the same hardware Protocols, in
place of the camera model; the simulator only supplies the scans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_agent.estimator import LANE_WIDTH_M
from robot_agent.hardware import LidarScan

LOOKAHEAD_M = 1.2  # rows are fitted on points this far ahead (late season hides more)
BEHIND_M = 0.3
LIDAR_FORWARD_M = 0.2  # the scanner's mount ahead of the body centre (the simulated robot's too)
MAX_TAN_HEADING = math.tan(
    math.radians(20.0)
)  # slopes searched without a prior: a robot starts aligned with its row
SLOPE_STEPS = 41
BIN_M = 0.02
INLIER_M = 0.06  # a point this close to a fitted row belongs to it
MIN_POINTS_PER_ROW = 3
ROW_BAND_M = 0.12  # first pass: points this close to a voted row may be its stalks
ALONG_BIN_M = 0.1  # one stalk candidate per this much of row
MIN_ROW_CLEARANCE_M = 0.15  # a row closer than this is inside the body (half width 0.16 m)
MIN_RANGE_M = 0.2  # returns nearer the scanner are leaves brushing its head, not rows
PRIOR_HEADING_WINDOW_DEG = 8.0  # with a prior: slopes within this of it
PRIOR_SLOPE_STEPS = 33
PRIOR_OFFSET_WINDOW_M = 0.12  # ... and the left row within this of where it was predicted
SIGMA_FLOOR_HEADING_DEG = (
    4.0  # measured: late-season fits with a prior err 2.5–4.8° mean L1 (docs/control.md)
)
SIGMA_FLOOR_RATIO = 0.06  # ... and 0.03–0.06 in d (mean L1)


@dataclass(frozen=True)
class RowPrior:
    """Where the rows are expected (the estimator's prediction), to narrow the search."""

    heading_deg: float
    d_left_m: float


@dataclass(frozen=True)
class RowFit:
    heading_deg: float
    distance_ratio: float
    d_left_m: float
    d_right_m: float
    sigma_heading_deg: float
    sigma_ratio: float
    inliers_left: int
    inliers_right: int
    stamp_s: float


def _vote(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    lane_width_m: float,
    prior: RowPrior | None,
) -> tuple[float, float] | None:
    """(b, a_L) of the slope and left intercept with the most evidence on the two rows; with
    a prior, only slopes and intercepts near it are considered. Each point votes with its
    range: a beam's footprint grows with range, so near clutter (a leaf across the lens of
    the scanner) would otherwise outvote a whole row further out."""
    weight = np.ones(len(x))
    best: tuple[float, float, float] | None = None
    reach = math.ceil(INLIER_M / BIN_M)
    if prior is None:
        slopes = np.linspace(-MAX_TAN_HEADING, MAX_TAN_HEADING, SLOPE_STEPS)
    else:
        centre = -math.radians(prior.heading_deg)
        span = math.radians(PRIOR_HEADING_WINDOW_DEG)
        slopes = np.tan(np.linspace(centre - span, centre + span, PRIOR_SLOPE_STEPS))
    for b in slopes:
        u = y - b * x
        sep = lane_width_m * math.sqrt(1.0 + b * b)
        lo = float(u.min()) - sep - BIN_M
        idx = np.floor((u - lo) / BIN_M).astype(np.int64)
        counts = np.bincount(idx, weights=weight, minlength=int(idx.max()) + 2 * reach + 2)
        window = np.convolve(counts, np.ones(2 * reach + 1), mode="same")
        shift = round(sep / BIN_M)
        if shift >= len(window):
            continue
        pair = window[shift:] + window[:-shift]  # left bin i + shift pairs with right bin i
        # the left row must lie left of the robot (a_L > 0) and the right row right of it
        centres_left = lo + (np.arange(shift, len(window)) + 0.5) * BIN_M
        # both rows at least MIN_ROW_CLEARANCE_M from the scanner, on their own sides
        clear = MIN_ROW_CLEARANCE_M * math.sqrt(1.0 + b * b)
        ok = (centres_left > clear) & (centres_left - sep < -clear)
        if prior is not None:
            expect = prior.d_left_m * math.sqrt(1.0 + b * b)
            ok &= np.abs(centres_left - expect) <= PRIOR_OFFSET_WINDOW_M
        if not np.any(ok):
            continue
        i = int(np.argmax(np.where(ok, pair, -1)))
        score = float(pair[i])
        if best is None or score > best[0]:
            best = (score, float(b), float(centres_left[i]))
    return None if best is None else (best[1], best[2])


def _outermost(
    x: NDArray[np.float64], resid: NDArray[np.float64], band_m: float, outward: float
) -> NDArray[np.bool_]:
    """Per ``ALONG_BIN_M`` of the row, the point within ``band_m`` of the line that lies
    furthest out of the lane: stalks stand at the row and leaves reach from them into the
    lane, so the outermost return of each stretch is the stalk (Higuti et al. use the
    same asymmetry)."""
    near = np.abs(resid) <= band_m
    pick = np.zeros(len(x), bool)
    if not np.any(near):
        return pick
    idx = np.flatnonzero(near)
    bins = np.floor(x[idx] / ALONG_BIN_M).astype(np.int64)
    order = np.lexsort((-outward * resid[idx], bins))  # by bin, outermost first
    first = np.ones(len(order), bool)
    first[1:] = bins[order][1:] != bins[order][:-1]
    pick[idx[order[first]]] = True
    return pick


def fit_rows(
    scan: LidarScan,
    lane_width_m: float = LANE_WIDTH_M,
    lidar_forward_m: float = 0.0,
    prior: RowPrior | None = None,
) -> RowFit | None:
    """The rows from one scan (distances at the body centre, ``lidar_forward_m`` behind the
    scanner), or None when too few points lie on either row."""
    pts = scan.points_m()
    if len(pts) == 0:
        return None
    x, y = pts[:, 0] + lidar_forward_m, pts[:, 1]
    keep = (
        (np.hypot(pts[:, 0], pts[:, 1]) >= MIN_RANGE_M)
        & (x > -BEHIND_M)
        & (x < LOOKAHEAD_M)
        & (np.abs(y) < 1.5 * lane_width_m)
    )
    x, y = x[keep], y[keep]
    if len(x) < 2 * MIN_POINTS_PER_ROW:
        return None
    voted = _vote(x, y, lane_width_m, prior)
    if voted is None:
        return None
    b, a_left = voted
    a_right = a_left - lane_width_m * math.sqrt(1.0 + b * b)
    sol = None
    for band in (ROW_BAND_M, INLIER_M):
        r_left = _outermost(x, y - (a_left + b * x), band, +1.0)
        r_right = _outermost(x, y - (a_right + b * x), band, -1.0) & ~r_left
        nl, nr = int(r_left.sum()), int(r_right.sum())
        if nl < MIN_POINTS_PER_ROW or nr < MIN_POINTS_PER_ROW:
            return None
        sel = r_left | r_right
        design = np.column_stack([r_left[sel], r_right[sel], x[sel]]).astype(float)
        sol, *_ = np.linalg.lstsq(design, y[sel], rcond=None)
        a_left, a_right, b = (float(v) for v in sol)
        resid = y[sel] - design @ sol
    assert sol is not None
    dof = max(1, len(resid) - 3)
    s2 = max(float(resid @ resid) / dof, 1e-6)
    cov = s2 * np.linalg.inv(design.T @ design)
    norm = math.sqrt(1.0 + b * b)
    d_left, d_right = a_left / norm, -a_right / norm
    if d_left <= 0.0 or d_right <= 0.0:
        return None
    width = d_left + d_right
    sigma_heading = math.degrees(math.sqrt(cov[2, 2]) / (1.0 + b * b))
    # d = aL / (aL − aR): ∂d/∂aL = −aR/(aL−aR)², ∂d/∂aR = aL/(aL−aR)²
    span = (a_left - a_right) ** 2
    g = np.array([-a_right / span, a_left / span, 0.0])
    sigma_ratio = math.sqrt(max(float(g @ cov @ g), 0.0))
    return RowFit(
        heading_deg=-math.degrees(math.atan(b)),
        distance_ratio=d_left / width,
        d_left_m=d_left,
        d_right_m=d_right,
        sigma_heading_deg=max(sigma_heading, SIGMA_FLOOR_HEADING_DEG),
        sigma_ratio=max(sigma_ratio, SIGMA_FLOOR_RATIO),
        inliers_left=nl,
        inliers_right=nr,
        stamp_s=scan.stamp_s,
    )
