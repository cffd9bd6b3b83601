"""Fit the conditional error model: the network's own errors on rendered frames, per crop,
growth stage and frame condition (``cropfollow sim fit-errors``).

An oracle drives each scenario (the true pose, so the frames are those of a well-controlled
robot's run, with its headings and offsets); every frame the agent reads is rendered and
given to the network, and its error against the truth is kept with the frame's condition
(``sim.error_conditions``). Per bin the fit keeps the median error as the bias, the median
and 95th percentile of |e − bias| (``ErrorComponent.fit``'s inputs), and the σ the network
reported on frames the mixture's core explains (|e − bias| ≤ ``CORE_SIGMAS`` σ) and on the
rest. The file also holds the overall ``model_l1`` (median and p95 of |e|), so that
``ErrorModel.from_metrics`` and every ``--metrics`` option read it as they read an
evaluation report.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robot_agent.agent import model_perceiver
from robot_agent.hardware import CameraFrame
from sim.closed_loop import (
    DEFAULT_KEY,
    DEFAULT_MODEL,
    LoopSpec,
    run_loop,
    sim_geometry,
    sim_visibility,
)
from sim.error_conditions import FrameConditions
from sim.noise_perception import CONDITIONAL_FORMAT, MIN_BIN_FRAMES, ErrorComponent
from sim.scenario import Scenario
from sim.world import SimWorld

CORE_SIGMAS = 2.0  # |e − bias| within this many core σ: a frame the core component explains
MIN_WIDE_FRAMES = 5  # fewer far misses than this: their reported σ is taken as the core's
FIT_SEEDS = (100, 101)  # seeds apart from the evaluation's (0, 1...): other fields
FIT_FPS = 20.0  # the evaluation's frame rate


@dataclass
class FrameErrors:
    """The network's errors on the frames of oracle runs, one entry per frame."""

    crop: list[str] = field(default_factory=list)
    stage: list[str] = field(default_factory=list)
    condition: list[str] = field(default_factory=list)
    heading_err_deg: list[float] = field(default_factory=list)
    ratio_err: list[float] = field(default_factory=list)
    heading_sigma_deg: list[float] = field(default_factory=list)
    ratio_sigma: list[float] = field(default_factory=list)
    heading_true_deg: list[float] = field(default_factory=list)
    ratio_true: list[float] = field(default_factory=list)
    run: list[int] = field(default_factory=list)  # which run (and row) the frame came from
    stamp_s: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.crop)


@dataclass
class _Collector:
    """Shown every rendered frame of a run: the network's answer against the truth."""

    net: Callable[[CameraFrame], Any]
    out: FrameErrors
    run: int = 0
    _conditions: dict[int, FrameConditions] = field(default_factory=dict)

    def __call__(self, world: SimWorld, frame: CameraFrame) -> None:
        truth = world.truth(annotation=False)
        if not 0.0 < truth.distance_ratio < 1.0:
            return  # the robot is out of its lane: no answer is right or wrong
        obs = self.net(frame)
        if obs is None:
            return
        cond = self._conditions.setdefault(id(world), FrameConditions(world))
        o, crop = self.out, world.scenario.crop
        o.crop.append(crop.kind)
        o.stage.append(crop.growth_stage)
        o.condition.append(cond())
        o.run.append(self.run * 1000 + len(self._conditions))  # a row's world is its own
        o.stamp_s.append(frame.stamp_s)
        o.heading_true_deg.append(truth.heading_deg)
        o.ratio_true.append(truth.distance_ratio)
        o.heading_err_deg.append(obs.heading_deg - truth.heading_deg)
        o.ratio_err.append(obs.distance_ratio - truth.distance_ratio)
        nan = float("nan")  # a model without σ outputs reports none
        o.heading_sigma_deg.append(nan if obs.sigma_heading_deg is None else obs.sigma_heading_deg)
        o.ratio_sigma.append(nan if obs.sigma_ratio is None else obs.sigma_ratio)


def collect(
    scenarios: Sequence[Scenario],
    seeds: Sequence[int] = FIT_SEEDS,
    distance_m: float = 40.0,
    model_path: Path = DEFAULT_MODEL,
    key_paths: Sequence[Path] = (DEFAULT_KEY,),
    fps: float = FIT_FPS,
    progress: Callable[[str], None] | None = None,
) -> FrameErrors:
    from robot_agent.perception import Perception

    out = FrameErrors()
    run = 0
    for sc in scenarios:
        for seed in seeds:
            spec = LoopSpec(sc, system="oracle", distance_m=distance_m, seed=seed, fps=fps)
            for path, what in [
                (model_path, "the model package"),
                *[(k, "the key") for k in key_paths],
            ]:
                if not Path(path).is_file():
                    raise ValueError(f"{what} {path} does not exist: give one with --model/--key")
            perception = Perception.from_file(
                model_path,
                list(key_paths),
                geometry=sim_geometry(spec),
                visibility=sim_visibility(spec),
            )
            before = len(out)
            run_loop(spec, observe=_Collector(model_perceiver(perception), out, run))
            run += 1
            if progress:
                progress(f"{sc.name} seed {seed}: {len(out) - before} frames")
    return out


def _correlation_s(centred: np.ndarray, run: np.ndarray, stamp_s: np.ndarray) -> float | None:
    """The AR(1) time constant of the errors: from the lag-one correlation of consecutive
    frames of the same run (τ = −Δt / ln ρ); 0 for errors that do not persist, None when
    the bin has no consecutive frames."""
    pair = (run[1:] == run[:-1]) & (np.diff(stamp_s) > 0)
    if pair.sum() < MIN_WIDE_FRAMES:
        return None
    a, b = centred[:-1][pair], centred[1:][pair]
    rho = float(np.sum(a * b) / max(np.sqrt(np.sum(a * a) * np.sum(b * b)), 1e-12))
    dt = float(np.median(np.diff(stamp_s)[pair]))
    return -dt / math.log(rho) if 0.0 < rho < 1.0 else (0.0 if rho <= 0.0 else None)


def _output_bin(
    err: np.ndarray, sigma: np.ndarray, run: np.ndarray, stamp_s: np.ndarray
) -> dict[str, float | None]:
    bias = float(np.median(err))
    centred = np.abs(err - bias)
    median, p95 = float(np.median(centred)), float(np.percentile(centred, 95))
    median = max(median, 1e-6)  # a perfect bin still needs a positive scale
    core = ErrorComponent.fit(median, max(p95, median)).sigma
    near = centred <= CORE_SIGMAS * core
    known = np.isfinite(sigma)

    def reported(sel: np.ndarray) -> float | None:
        return float(np.median(sigma[sel & known])) if (sel & known).any() else None

    sigma_core = reported(near)
    sigma_wide = reported(~near) if (~near & known).sum() >= MIN_WIDE_FRAMES else sigma_core
    return {
        "bias": bias,
        "correlation_s": _correlation_s(err - bias, run, stamp_s),
        "median": median,
        "p95": max(p95, median),
        "sigma_core": sigma_core,
        "sigma_wide": sigma_wide,
    }


def fit(errors: FrameErrors, model: str, scenarios: Sequence[str]) -> dict[str, Any]:
    """The metrics file's content: ``model_l1`` overall and the ``conditional`` bins."""
    if len(errors) < MIN_BIN_FRAMES:
        raise ValueError(
            f"only {len(errors)} frames were measured; fitting needs at least {MIN_BIN_FRAMES}: "
            "drive more (--distance) or more scenarios"
        )
    crop, stage, cond = (np.asarray(a) for a in (errors.crop, errors.stage, errors.condition))
    eh, ed = np.asarray(errors.heading_err_deg), np.asarray(errors.ratio_err)
    sh, sd = np.asarray(errors.heading_sigma_deg), np.asarray(errors.ratio_sigma)
    run, stamp = np.asarray(errors.run), np.asarray(errors.stamp_s, float)
    if len(run) != len(errors) or len(stamp) != len(errors):  # no sequence: no persistence
        run, stamp = np.arange(len(errors)), np.zeros(len(errors))
    bins = []
    for c, g in sorted(set(zip(crop.tolist(), stage.tolist(), strict=True))):
        pair = (crop == c) & (stage == g)
        for k in ["*", *sorted(set(cond[pair].tolist()))]:
            sel = pair if k == "*" else pair & (cond == k)
            bins.append(
                {
                    "crop": c,
                    "growth_stage": g,
                    "condition": k,
                    "frames": int(sel.sum()),
                    "heading_deg": _output_bin(eh[sel], sh[sel], run[sel], stamp[sel]),
                    "distance_ratio": _output_bin(ed[sel], sd[sel], run[sel], stamp[sel]),
                }
            )

    def l1(e: np.ndarray) -> dict[str, float]:
        a = np.abs(e)
        return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}

    return {
        "model_l1": {"heading_deg": l1(eh), "distance_ratio": l1(ed)},
        "conditional": {
            "format": CONDITIONAL_FORMAT,
            "model": model,
            "scenarios": list(scenarios),
            "frames": len(errors),
            "bins": bins,
        },
    }


def write(content: dict[str, Any], path: Path) -> None:
    if path.exists() and path.is_dir():
        raise ValueError(f"{path} is a folder: give a file name for the error model (.json)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(content, indent=2) + "\n")
    tmp.replace(path)  # a reader never sees half a file
