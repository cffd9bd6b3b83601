"""Offline evaluation: the paper's table (mean, median, 95th percentile of L1 error in heading
and d) for the median-predictor baseline and the model, broken down by growth stage, crop,
scenario and (for randomised-camera datasets) camera mount, with σ calibration and plots,
written as a markdown report.

The model is a training checkpoint (torch) or a model package (onnxruntime, exactly the
network the robot runs). The frames are the validation runs recorded with the model when
the data folder has them (``split="auto"``), else the whole folder. The baseline predicts
the median label of the folder's other frames (its training frames), as the paper's
"median" row does.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cropfollow.modelpack import PACKAGE_SUFFIX, load_public_key, open_package
from cropfollow.preprocess import InputSpec
from training.data import FrameSet, LabelRow, load_frames, read_labels, to_input

# Camera-mount bins of the breakdown, for datasets with camera_* columns
# (`cropfollow sim dataset --randomise-camera` draws pitch -5..15° down and height 0.2-0.6 m,
# sim/dataset.py MOUNT_*). Edges split that range into 5° and 0.1 m steps; the bins are open
# at both ends so a mount outside the range still lands in one. The default mount (10° down,
# 0.32 m) falls in the bins "10.." and "0.3..0.4".
MOUNT_PITCH_BIN_EDGES_DEG: tuple[float, ...] = (0.0, 5.0, 10.0)
MOUNT_HEIGHT_BIN_EDGES_M: tuple[float, ...] = (0.3, 0.4, 0.5)
MOUNT_BIN_EDGES: dict[str, tuple[float, ...]] = {
    "camera_pitch_deg": MOUNT_PITCH_BIN_EDGES_DEG,
    "camera_height_m": MOUNT_HEIGHT_BIN_EDGES_M,
}


@dataclass(frozen=True)
class L1Stats:
    mean: float
    median: float
    p95: float

    @classmethod
    def of(cls, err: np.ndarray) -> L1Stats:
        e = np.abs(err)
        return cls(float(e.mean()), float(np.median(e)), float(np.percentile(e, 95)))


def l1_table(
    pred_h: np.ndarray, pred_d: np.ndarray, true_h: np.ndarray, true_d: np.ndarray
) -> dict[str, L1Stats]:
    return {
        "heading_deg": L1Stats.of(pred_h - true_h),
        "distance_ratio": L1Stats.of(pred_d - true_d),
    }


def calibration(err: np.ndarray, sigma: np.ndarray) -> dict[str, float]:
    """Share of |error| within 1σ and 2σ (a calibrated Gaussian: 68.3% and 95.4%)."""
    z = np.abs(err) / np.maximum(sigma, 1e-12)
    return {"within_1sigma": float(np.mean(z <= 1.0)), "within_2sigma": float(np.mean(z <= 2.0))}


def bin_label(value: float, edges: tuple[float, ...]) -> str:
    """The bin of ``value`` between sorted ``edges``: "..e0", "e0..e1", ..., "eN.." (lower
    edge inclusive, upper exclusive)."""
    lower = [e for e in edges if e <= value]
    upper = [e for e in edges if e > value]
    lo = f"{lower[-1]:g}" if lower else ""
    hi = f"{upper[0]:g}" if upper else ""
    return f"{lo}..{hi}"


def _bin_sort_key(label: str) -> float:
    lo = label.split("..", 1)[0]
    return float(lo) if lo else float("-inf")


def read_extra_columns(data: Path, images: list[str]) -> dict[str, list[str]]:
    """The scenario and camera mount columns of ``data/labels.csv`` for ``images`` in order;
    a column the file lacks is left out, a frame without a value gets ""."""
    wanted = ("scenario", *MOUNT_BIN_EDGES)
    with (data / "labels.csv").open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        present = [c for c in wanted if c in (reader.fieldnames or [])]
        by_image = {r["image"]: r for r in reader}
    return {c: [(by_image[i].get(c) or "").strip() for i in images] for c in present}


def breakdown_groups(rows: list[LabelRow], extra: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Frame masks of the breakdown: growth stage, crop, scenario and camera-mount bins."""
    groups: dict[str, np.ndarray] = {}
    for attr in ("growth_stage", "crop"):
        for value in sorted({getattr(r, attr) for r in rows if getattr(r, attr)}):
            groups[f"{attr}={value}"] = np.array([getattr(r, attr) == value for r in rows])
    scenarios = extra.get("scenario", [])
    for value in sorted({v for v in scenarios if v}):
        groups[f"scenario={value}"] = np.array([v == value for v in scenarios])
    for column, edges in MOUNT_BIN_EDGES.items():
        if column not in extra:
            continue
        labels = []
        for n, v in enumerate(extra[column]):
            if not v:
                labels.append("")
                continue
            try:
                labels.append(bin_label(float(v), edges))
            except ValueError as exc:
                raise ValueError(
                    f"labels.csv: {column} of {rows[n].image} must be a number, got {v!r}"
                ) from exc
        for label in sorted({b for b in labels if b}, key=_bin_sort_key):
            groups[f"{column}={label}"] = np.array([b == label for b in labels])
    return groups


class Predictor:
    """Predictions in physical units from a checkpoint or a package."""

    def __init__(self, source: Path, keys: list[Path] | None = None) -> None:
        self.source = source
        self.validation_runs: list[str] = []
        if source.suffix == PACKAGE_SUFFIX:
            from training.export import run_onnx, session

            package = open_package(source, [load_public_key(k) for k in keys or []])
            self.spec = InputSpec.from_dict(package.manifest.input)
            self._sess = session(package.network_bytes())
            one_row = package.one_row_network_bytes()
            # the package's second network (robot_agent.perception answers with it where the
            # main one's result sees one row with the canopy open)
            self._one_row_sess = None if one_row is None else session(one_row)
            self._run_onnx = run_onnx
            self.validation_runs = list(package.manifest.training.get("validation_runs", []))
            self.name = (
                f"{package.manifest.name} {package.manifest.version} ({package.manifest.precision})"
            )
            self.family = package.manifest.family
            self._torch = None
        else:
            from training.keypoint_train import is_keypoint_checkpoint, load_keypoint_checkpoint
            from training.train import load_checkpoint

            if is_keypoint_checkpoint(source):
                model, kconfig, state = load_keypoint_checkpoint(source)
                self.family = "keypoints"
                self.spec = InputSpec(kconfig.model.input_width, kconfig.model.input_height)
            else:
                model, config, state = load_checkpoint(source)
                self.family = "regression"
                self.spec = InputSpec(config.model.input_width, config.model.input_height)
            self._torch = model
            self._one_row_sess = None
            self.validation_runs = list(state.get("val_runs", []))
            self.name = f"checkpoint {source} (epoch {state.get('epoch')})"

    def __call__(self, frames: FrameSet, data: Path | None = None) -> dict[str, np.ndarray]:
        """φ, d (and σ) per frame. A keypoint model's keypoints are decoded with each frame's
        camera and attitude from ``data`` (``training.keypoint_data``), as a robot decodes
        them with its calibration and IMU."""
        if self.family == "keypoints":
            return self._keypoints(frames, data)
        x = to_input(torch.from_numpy(frames.images), self.spec)
        if self._torch is not None:
            from training.train import predict

            return predict(self._torch, frames, self.spec)
        return self._run_onnx(self._sess, x.numpy())

    @property
    def has_one_row_network(self) -> bool:
        return self._one_row_sess is not None

    def one_row(self, frames: FrameSet) -> dict[str, np.ndarray]:
        """The package's one-row network's φ, d (and σ) on every frame."""
        if self._one_row_sess is None:
            raise ValueError(f"{self.name} has no one-row network")
        x = to_input(torch.from_numpy(frames.images), self.spec)
        return self._run_onnx(self._one_row_sess, x.numpy())

    def _keypoints(self, frames: FrameSet, data: Path | None) -> dict[str, np.ndarray]:
        from cropfollow.keypoints import (
            BLIND_DISTANCE_SIGMA,
            BLIND_HEADING_SIGMA_DEG,
            KEYPOINT_OUTPUTS,
            KEYPOINT_SIGMA_OUTPUTS,
            KeypointError,
            decode_with_sigma,
        )
        from training.keypoint_data import read_keypoint_targets

        if data is None:
            raise ValueError("a keypoint model's predictions need the dataset's cameras")
        if self._torch is not None:
            from training.keypoint_train import predict_keypoints

            points, sigma = predict_keypoints(self._torch, frames, self.spec)  # type: ignore[arg-type]
        else:
            out = self._run_onnx(
                self._sess, to_input(torch.from_numpy(frames.images), self.spec).numpy()
            )
            points = np.stack([out[n] for n in KEYPOINT_OUTPUTS], axis=1)
            sigma = np.stack([out[n] for n in KEYPOINT_SIGMA_OUTPUTS], axis=1)
        targets = read_keypoint_targets(data, frames.rows, self.spec.width, self.spec.height)
        n = len(frames)
        res = {
            "heading_deg": np.zeros(n),
            "distance_ratio": np.full(n, 0.5),
            "heading_sigma_deg": np.full(n, BLIND_HEADING_SIGMA_DEG),
            "distance_ratio_sigma": np.full(n, BLIND_DISTANCE_SIGMA),
            "decoded": np.zeros(n, bool),
        }
        for i in range(n):
            try:
                r = decode_with_sigma(points[i], sigma[i], targets.cameras[i], targets.down[i])
            except KeypointError:
                continue  # reported as the robot reports it: blind, φ 0 and d ½
            res["heading_deg"][i], res["distance_ratio"][i] = r.heading_deg, r.distance_ratio
            res["heading_sigma_deg"][i] = min(r.heading_sigma_deg or 0.0, BLIND_HEADING_SIGMA_DEG)
            res["distance_ratio_sigma"][i] = min(
                r.distance_ratio_sigma or 0.0, BLIND_DISTANCE_SIGMA
            )
            res["decoded"][i] = True
        return res


def _fmt(s: L1Stats, digits: int) -> str:
    return f"{s.mean:.{digits}f} / {s.median:.{digits}f} / {s.p95:.{digits}f}"


def evaluate(
    source: Path,
    data: Path,
    report_dir: Path,
    *,
    keys: list[Path] | None = None,
    split: str = "auto",
) -> dict[str, Any]:
    """Write report.md, metrics.json and plots to ``report_dir``; return the metrics."""
    predictor = Predictor(source, keys)
    rows = read_labels(data)
    val_runs = set(predictor.validation_runs)
    if split == "auto":
        split = "val" if val_runs and any(r.run in val_runs for r in rows) else "all"
    if split == "val":
        eval_rows = [r for r in rows if r.run in val_runs]
        other = [r for r in rows if r.run not in val_runs]
        if not eval_rows:
            raise ValueError(f"none of the model's validation runs are in {data}; use --split all")
    else:
        eval_rows, other = rows, []
    frames = load_frames(data, eval_rows, predictor.spec)
    pred = predictor(frames, data)
    base_rows: list[LabelRow] = other or eval_rows
    median_h = float(np.median([r.heading_deg for r in base_rows]))
    median_d = float(np.median([r.distance_ratio for r in base_rows]))
    th, td = frames.heading_deg, frames.distance_ratio
    model_tab = l1_table(pred["heading_deg"], pred["distance_ratio"], th, td)
    base_tab = l1_table(np.full_like(th, median_h), np.full_like(td, median_d), th, td)
    metrics: dict[str, Any] = {
        "model": predictor.name,
        "data": str(data),
        "split": split,
        "frames": len(frames),
        "family": predictor.family,
        "model_l1": {k: v.__dict__ for k, v in model_tab.items()},
        "median_baseline_l1": {k: v.__dict__ for k, v in base_tab.items()},
        "baseline_over_model_mean_l1": {
            k: base_tab[k].mean / max(model_tab[k].mean, 1e-12) for k in model_tab
        },
        "breakdown": {},
    }
    extra = read_extra_columns(data, [r.image for r in eval_rows])
    mount_columns = [c for c in MOUNT_BIN_EDGES if c in extra]
    if mount_columns:
        metrics["mount_bin_edges"] = {c: list(MOUNT_BIN_EDGES[c]) for c in mount_columns}
    groups = breakdown_groups(eval_rows, extra)
    for name, mask in groups.items():
        tab = l1_table(pred["heading_deg"][mask], pred["distance_ratio"][mask], th[mask], td[mask])
        # The same baseline predictor (the median label) on the subset's frames.
        btab = l1_table(
            np.full(int(mask.sum()), median_h),
            np.full(int(mask.sum()), median_d),
            th[mask],
            td[mask],
        )
        metrics["breakdown"][name] = {
            "frames": int(mask.sum()),
            **{k: v.__dict__ for k, v in tab.items()},
            "median_baseline_l1": {k: v.__dict__ for k, v in btab.items()},
            "baseline_over_model_mean_l1": {k: btab[k].mean / max(tab[k].mean, 1e-12) for k in tab},
        }
    if predictor.has_one_row_network and predictor.family != "keypoints":
        one = predictor.one_row(frames)
        tab = l1_table(one["heading_deg"], one["distance_ratio"], th, td)
        metrics["one_row_network"] = {
            "l1": {k: v.__dict__ for k, v in tab.items()},
            "by_scenario": {},
        }
        if "heading_sigma_deg" in one:
            metrics["one_row_network"]["sigma_calibration"] = {
                "heading_deg": calibration(one["heading_deg"] - th, one["heading_sigma_deg"]),
                "distance_ratio": calibration(
                    one["distance_ratio"] - td, one["distance_ratio_sigma"]
                ),
            }
        for name, mask in groups.items():
            if not name.startswith("scenario="):
                continue
            # beside the main network's own row of the breakdown, on the same frames
            sub = l1_table(
                one["heading_deg"][mask], one["distance_ratio"][mask], th[mask], td[mask]
            )
            metrics["one_row_network"]["by_scenario"][name.removeprefix("scenario=")] = {
                "frames": int(mask.sum()),
                **{k: v.__dict__ for k, v in sub.items()},
            }
    if "decoded" in pred:
        # keypoints that did not decode count with the blind result's error (φ 0, d ½)
        metrics["not_decoded"] = int((~pred["decoded"]).sum())
    if "heading_sigma_deg" in pred:
        metrics["sigma_calibration"] = {
            "heading_deg": calibration(pred["heading_deg"] - th, pred["heading_sigma_deg"]),
            "distance_ratio": calibration(
                pred["distance_ratio"] - td, pred["distance_ratio_sigma"]
            ),
        }
    report_dir.mkdir(parents=True, exist_ok=True)
    _plots(report_dir, pred, th, td)
    (report_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (report_dir / "report.md").write_text(_markdown(metrics))
    return metrics


def _plots(report_dir: Path, pred: dict[str, np.ndarray], th: np.ndarray, td: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eh = pred["heading_deg"] - th
    ed = pred["distance_ratio"] - td
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    ax[0].hist(eh, bins=60, color="#3a7d44")
    ax[0].set_xlabel("heading error (°)")
    ax[1].hist(ed, bins=60, color="#3a5a7d")
    ax[1].set_xlabel("ratio d error")
    for a in ax:
        a.set_ylabel("frames")
    fig.tight_layout()
    fig.savefig(report_dir / "error_histograms.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    ax[0].scatter(th, np.abs(eh), s=3, alpha=0.4, color="#3a7d44")
    ax[0].set_xlabel("true heading (°)")
    ax[0].set_ylabel("|heading error| (°)")
    ax[1].scatter(td, np.abs(ed), s=3, alpha=0.4, color="#3a5a7d")
    ax[1].set_xlabel("true d")
    ax[1].set_ylabel("|d error|")
    fig.tight_layout()
    fig.savefig(report_dir / "error_vs_truth.png", dpi=110)
    plt.close(fig)


def _markdown(m: dict[str, Any]) -> str:
    mh, md = m["model_l1"]["heading_deg"], m["model_l1"]["distance_ratio"]
    bh, bd = m["median_baseline_l1"]["heading_deg"], m["median_baseline_l1"]["distance_ratio"]
    lines = [
        "# Perception evaluation",
        "",
        f"Model: {m['model']}  ",
        f"Data: `{m['data']}` ({m['split']} split, {m['frames']} frames)",
        "",
    ]
    if m.get("family") == "keypoints":
        lines += [
            "Family: keypoints — φ and d decoded from the predicted keypoints with each "
            "frame's camera and attitude; "
            f"{m.get('not_decoded', 0)} frame(s) did not decode and count as φ 0, d ½.",
            "",
        ]
    lines += [
        "L1 error (the paper's table): mean | median | 95th percentile",
        "",
        "| predictor | heading ° (mean / median / p95) | d (mean / median / p95) |",
        "|---|---|---|",
        f"| median baseline | {_fmt(L1Stats(**bh), 2)} | {_fmt(L1Stats(**bd), 4)} |",
        f"| model | {_fmt(L1Stats(**mh), 2)} | {_fmt(L1Stats(**md), 4)} |",
        "",
        f"Baseline / model mean L1: heading {m['baseline_over_model_mean_l1']['heading_deg']:.1f}x, "
        f"d {m['baseline_over_model_mean_l1']['distance_ratio']:.1f}x (paper: 5.7x and 12x).",
        "",
    ]
    if m["breakdown"]:
        lines += [
            "## By growth stage, crop, scenario and camera mount",
            "",
            "Model L1 error; baseline / model is the median baseline's mean L1 over the "
            "model's on the same frames.",
            "",
            "| subset | frames | heading ° mean / median / p95 | d mean / median / p95 "
            "| baseline / model heading | baseline / model d |",
            "|---|---|---|---|---|---|",
        ]
        for name, b in m["breakdown"].items():
            r = b["baseline_over_model_mean_l1"]
            lines.append(
                f"| {name} | {b['frames']} | {_fmt(L1Stats(**b['heading_deg']), 2)} "
                f"| {_fmt(L1Stats(**b['distance_ratio']), 4)} "
                f"| {r['heading_deg']:.1f}x | {r['distance_ratio']:.1f}x |"
            )
        lines.append("")
        if "mount_bin_edges" in m:
            edges = "; ".join(
                f"{c}: {', '.join(f'{e:g}' for e in es)}" for c, es in m["mount_bin_edges"].items()
            )
            lines += [
                f"Camera-mount bins are lower..upper (lower inclusive), edges {edges}.",
                "",
            ]
    if "one_row_network" in m:
        o = m["one_row_network"]
        oh, od = o["l1"]["heading_deg"], o["l1"]["distance_ratio"]
        lines += [
            "## The package's one-row network",
            "",
            "On the robot it answers instead of the main network only where the main one's "
            "result sees exactly one row with the canopy open (row visibility, from the "
            "frame's pixels and the camera's geometry); these labels cannot say which frames "
            "those are, so here it is scored on every frame beside the main one.",
            "",
            "| network | heading ° (mean / median / p95) | d (mean / median / p95) |",
            "|---|---|---|",
            f"| main | {_fmt(L1Stats(**mh), 2)} | {_fmt(L1Stats(**md), 4)} |",
            f"| one-row | {_fmt(L1Stats(**oh), 2)} | {_fmt(L1Stats(**od), 4)} |",
            "",
        ]
        if o["by_scenario"]:
            lines += [
                "| scenario | frames | main: heading ° / d mean | one-row: heading ° / d mean |",
                "|---|---|---|---|",
            ]
            for name, b in o["by_scenario"].items():
                main = m["breakdown"][f"scenario={name}"]
                lines.append(
                    f"| {name} | {b['frames']} "
                    f"| {main['heading_deg']['mean']:.2f} / {main['distance_ratio']['mean']:.4f} "
                    f"| {b['heading_deg']['mean']:.2f} / {b['distance_ratio']['mean']:.4f} |"
                )
            lines.append("")
    if "sigma_calibration" in m:
        c = m["sigma_calibration"]
        lines += [
            "## Calibration of σ",
            "",
            "Share of errors within 1σ and 2σ (a calibrated Gaussian: 68.3% and 95.4%).",
            "",
            "| output | within 1σ | within 2σ |",
            "|---|---|---|",
            f"| heading | {c['heading_deg']['within_1sigma']:.1%} | {c['heading_deg']['within_2sigma']:.1%} |",
            f"| d | {c['distance_ratio']['within_1sigma']:.1%} | {c['distance_ratio']['within_2sigma']:.1%} |",
            "",
        ]
    lines += [
        "## Plots",
        "",
        "![error histograms](error_histograms.png)",
        "",
        "![error against truth](error_vs_truth.png)",
        "",
    ]
    return "\n".join(lines)
