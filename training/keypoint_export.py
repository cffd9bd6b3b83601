"""Export a keypoint-family checkpoint: ONNX and INT8 as the regression family's, checked on
φ and d decoded by geometry (``cropfollow.keypoints``) with each check frame's camera.

σ calibration: each keypoint coordinate's σ is scaled so that it covers 68.27% of that
coordinate's errors on held-out frames (the regression family scales φ's and d's σ the same
way); φ's and d's σ then follow through the decoding's Jacobian. The INT8 check is the
regression family's: the decoded φ and d of the INT8 network within 0.1° and 0.005 mean L1 of
the FP32 network's on the same frames.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cropfollow.keypoints import KEYPOINT_OUTPUTS, KEYPOINT_SIGMA_OUTPUTS
from cropfollow.preprocess import InputSpec
from training.data import load_frames, to_input
from training.export import (
    INPUT_NAME,
    INT8_HEADING_TOL_DEG,
    INT8_RATIO_TOL,
    SIGMA_COVERAGE,
    ExportError,
    ExportResult,
    check_and_calibration_rows,
    onnx_pair,
)
from training.keypoint_data import read_keypoint_targets
from training.keypoint_model import KeypointModel
from training.keypoint_train import FAMILY, decode_all, load_keypoint_checkpoint

KEYPOINT_OUTPUT_UNITS = {
    **{
        n: ("px", "row keypoint coordinate in the network's input pixels") for n in KEYPOINT_OUTPUTS
    },
    **{n: ("px", "standard deviation of the keypoint coordinate") for n in KEYPOINT_SIGMA_OUTPUTS},
}


@torch.no_grad()
def calibrate_keypoint_sigma(
    model: KeypointModel, x: np.ndarray, target: np.ndarray, valid: np.ndarray
) -> list[float]:
    """Per-coordinate σ scales covering 68.27% of held-out errors, baked into the model."""
    model.eval()
    model.sigma_scale.fill_(1.0)
    mean, sigma = model.decode_logits(*model.logits(torch.from_numpy(x)))
    ratio = np.abs(mean.numpy() - target) / sigma.numpy()
    scales = []
    for i in range(6):
        r = ratio[valid[:, i], i]
        scales.append(float(np.quantile(r, SIGMA_COVERAGE)) if len(r) else 1.0)
    model.sigma_scale.copy_(torch.tensor(scales))
    return scales


def _points(outputs: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([outputs[n] for n in KEYPOINT_OUTPUTS], axis=1)


def export_keypoints(
    checkpoint: Path, data: Path, out: Path, *, frames: int = 300, int8_required: bool = True
) -> ExportResult:
    """``training.export.export`` for the keypoint family (same files, same checks)."""
    model, config, state = load_keypoint_checkpoint(checkpoint)
    w, h = config.model.input_width, config.model.input_height
    spec = InputSpec(w, h)
    out.mkdir(parents=True, exist_ok=True)
    val_rows, cal_rows = check_and_calibration_rows(data, config.seed, frames)
    val = load_frames(data, val_rows, spec)
    cal = load_frames(data, cal_rows, spec)
    targets = read_keypoint_targets(data, val_rows, w, h)
    x_val = to_input(torch.from_numpy(val.images), spec).numpy()
    x_cal = to_input(torch.from_numpy(cal.images), spec).numpy()
    sigma_scale = calibrate_keypoint_sigma(model, x_val, targets.points_px, targets.valid)
    fp32, int8, parity, ort_fp32, ort_int8 = onnx_pair(model, spec, out, x_val, x_cal)
    h32, d32, ok32 = decode_all(_points(ort_fp32), targets)
    h8, d8, ok8 = decode_all(_points(ort_int8), targets)
    both = ok32 & ok8
    diff = {
        "heading_deg": float(np.mean(np.abs(h8 - h32)[both])) if both.any() else float("inf"),
        "distance_ratio": float(np.mean(np.abs(d8 - d32)[both])) if both.any() else float("inf"),
        "keypoints_px": float(np.mean(np.abs(_points(ort_int8) - _points(ort_fp32)))),
    }
    int8_ok = (
        diff["heading_deg"] <= INT8_HEADING_TOL_DEG
        and diff["distance_ratio"] <= INT8_RATIO_TOL
        and int((ok32 & ~ok8).sum()) == 0
    )
    fp32_l1 = {
        "heading_deg": float(np.mean(np.abs(h32 - val.heading_deg)[ok32])),
        "distance_ratio": float(np.mean(np.abs(d32 - val.distance_ratio)[ok32])),
        "not_decoded": int((~ok32).sum()),
    }
    report: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "epoch": state.get("epoch"),
        "family": FAMILY,
        "variant": "combined",
        "sigma": True,
        "sigma_scale": dict(zip(KEYPOINT_OUTPUTS, sigma_scale, strict=True)),
        "input": spec.to_dict(),
        "input_name": INPUT_NAME,
        "outputs": [
            {
                "name": n,
                "unit": KEYPOINT_OUTPUT_UNITS[n][0],
                "description": KEYPOINT_OUTPUT_UNITS[n][1],
            }
            for n in model.output_names()
        ],
        "torch_vs_onnxruntime_max_abs": parity,
        "int8_vs_fp32_mean_l1": diff,
        "int8_within_target": int8_ok,
        "fp32_decoded_l1_on_check_frames": fp32_l1,
        "check_frames": len(val),
        "calibration_frames": len(cal),
        "training": {
            "data": str(data),
            "config": config.to_dict(),
            "epochs_trained": state.get("epoch"),
            "validation_runs": state.get("val_runs", []),
            "final_metrics": state.get("metrics", {}),
        },
        "fp32_bytes": fp32.stat().st_size,
        "int8_bytes": int8.stat().st_size,
    }
    (out / "export.json").write_text(json.dumps(report, indent=2) + "\n")
    if not int8_ok and int8_required:
        raise ExportError(
            f"INT8 differs from FP32 by {diff['heading_deg']:.3f}° and "
            f"{diff['distance_ratio']:.4f} mean L1 decoded (targets ≤ {INT8_HEADING_TOL_DEG}° "
            f"and ≤ {INT8_RATIO_TOL}); FP32 export kept in {out}"
        )
    return ExportResult(fp32, int8, report)
