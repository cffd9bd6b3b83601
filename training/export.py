"""Export a trained model to ONNX and a static INT8 (QDQ, per-channel) model, checking both.

The export checks itself: torch and onnxruntime must agree on the same images, and the INT8
network must stay within ``INT8_HEADING_TOL_DEG`` / ``INT8_RATIO_TOL`` mean L1 of the FP32
one on validation frames (DESIGN.md, "Targets"). ``export.json`` records the checks, the
input spec and the outputs, for ``cropfollow model pack``.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cropfollow.preprocess import InputSpec
from training.data import LabelRow, load_frames, read_labels, split_by_run, to_input
from training.model import PerceptionModel
from training.train import TrainConfig, load_checkpoint

INPUT_NAME = "image"
ORT_TOL = 1e-3  # torch vs onnxruntime FP32, max abs difference in output units
INT8_HEADING_TOL_DEG = 0.1  # DESIGN.md: INT8 vs FP32 ≤ 0.1° heading mean L1 difference
INT8_RATIO_TOL = 0.005  # DESIGN.md: ≤ 0.005 ratio
CALIBRATION_FRAMES = 512
QUANTIZED_OPS = ["Conv"]
# Convolutions left in float: the first one (it sees the image, whose 8-bit steps it would
# quantise a second time) and the head's (its 20 cells of output feed φ and d directly). A
# fine-tuned sim-0.2 missed the INT8 target with them quantised (0.164° mean L1 vs FP32) and
# met it without (0.087°), at about a millisecond more per frame (`cropfollow model export`;
# docs/perception.md "Export").
FLOAT_CONV_SUFFIXES = ("/trunk/conv1/Conv", "/head_conv/head_conv.0/Conv")
# Activation ranges from the 99.99th percentile rather than min/max: a few extreme pixels in
# the calibration frames would otherwise stretch the range and coarsen every step.
CALIBRATION_PERCENTILE = 99.999
OUTPUT_UNITS = {
    "heading_deg": ("deg", "heading φ, counter-clockwise positive"),
    "distance_ratio": ("1", "d = d_L / (d_L + d_R)"),
    "heading_sigma_deg": ("deg", "standard deviation of heading_deg"),
    "distance_ratio_sigma": ("1", "standard deviation of distance_ratio"),
}


class ExportError(RuntimeError):
    """An export whose self-check failed."""


def export_onnx(model: Any, spec: InputSpec, path: Path) -> None:
    """``model``: a module with ``output_names()`` (either family)."""
    model.eval()
    dummy = torch.zeros(1, 3, spec.height, spec.width)
    torch.onnx.export(
        model,
        (dummy,),
        str(path),
        input_names=[INPUT_NAME],
        output_names=list(model.output_names()),
        dynamic_axes={INPUT_NAME: {0: "batch"}, **{n: {0: "batch"} for n in model.output_names()}},
        opset_version=17,
        dynamo=False,
    )


def session(path: Path | bytes, threads: int = 2):  # type: ignore[no-untyped-def]
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(
        path if isinstance(path, bytes) else str(path), so, providers=["CPUExecutionProvider"]
    )


def run_onnx(sess: Any, x: np.ndarray, batch: int = 32) -> dict[str, np.ndarray]:
    names = [o.name for o in sess.get_outputs()]
    outs: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for a in range(0, len(x), batch):
        for n, v in zip(names, sess.run(names, {INPUT_NAME: x[a : a + batch]}), strict=True):
            outs[n].append(v)
    return {n: np.concatenate(v) for n, v in outs.items()}


def quantize_int8(fp32: Path, out: Path, calibration: np.ndarray) -> None:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.items = iter(calibration[i : i + 1] for i in range(len(calibration)))

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self.items, None)
            return None if x is None else {INPUT_NAME: x}

    import onnx

    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32), str(prepared), skip_symbolic_shape=True)
        float_convs = [
            n.name
            for n in onnx.load(str(prepared)).graph.node
            if n.op_type == "Conv" and n.name.endswith(FLOAT_CONV_SUFFIXES)
        ]
        # Convolutions carry nearly all the compute; the fully connected head and the output
        # scaling stay in float, where a quantisation step would land directly on φ and d.
        quantize_static(
            str(prepared),
            str(out),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=QUANTIZED_OPS,
            nodes_to_exclude=float_convs,
            calibrate_method=CalibrationMethod.Percentile,
            extra_options={"CalibPercentile": CALIBRATION_PERCENTILE},
        )


SIGMA_COVERAGE = 0.6827  # a calibrated Gaussian σ covers 68.27% of errors


@torch.no_grad()
def calibrate_sigma(model: PerceptionModel, x: np.ndarray, frames: Any) -> dict[str, float]:
    """Scale each σ so that it covers 68.27% of the errors on held-out frames, and bake the
    scale into the model (its ``sigma_scale`` buffer) before export. Training's Gaussian NLL
    with augmentation leaves σ over-cautious; the estimator takes σ as its R, so the scale
    matters. Returns the scales applied."""
    model.eval()
    model.sigma_scale.fill_(1.0)
    heading, ratio, s_h, s_d = (t.numpy() for t in model(torch.from_numpy(x)))
    k_h = float(np.quantile(np.abs(heading - frames.heading_deg) / s_h, SIGMA_COVERAGE))
    k_d = float(np.quantile(np.abs(ratio - frames.distance_ratio) / s_d, SIGMA_COVERAGE))
    model.sigma_scale.copy_(torch.tensor([k_h, k_d]))
    return {"heading": k_h, "distance_ratio": k_d}


@dataclass(frozen=True)
class ExportResult:
    fp32: Path
    int8: Path
    report: dict[str, Any]


def check_and_calibration_rows(
    data: Path, seed: int, frames: int
) -> tuple[list[LabelRow], list[LabelRow]]:
    """The export's frames, drawn the same way for every family: up to ``frames`` validation
    frames of the run split of ``seed`` (training frames where there are none) to check on,
    and up to ``CALIBRATION_FRAMES`` training frames to calibrate INT8 with."""
    train_rows, val_rows = split_by_run(read_labels(data), seed)
    rng = np.random.default_rng(0)
    check = (
        [
            val_rows[i]
            for i in sorted(rng.choice(len(val_rows), min(frames, len(val_rows)), replace=False))
        ]
        if val_rows
        else train_rows[:frames]
    )
    cal = [
        train_rows[i]
        for i in sorted(
            rng.choice(len(train_rows), min(CALIBRATION_FRAMES, len(train_rows)), replace=False)
        )
    ]
    return check, cal


def onnx_pair(
    model: Any, spec: InputSpec, out: Path, x_check: np.ndarray, x_cal: np.ndarray
) -> tuple[Path, Path, dict[str, float], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """FP32 ONNX checked against torch on ``x_check`` (ExportError beyond ORT_TOL), then INT8
    calibrated on ``x_cal``: (fp32, int8, torch-vs-onnxruntime max |Δ| per output, the FP32
    and the INT8 network's outputs on ``x_check``). ``model``: any module with
    ``output_names()`` whose forward gives those outputs."""
    fp32, int8 = out / "model.fp32.onnx", out / "model.int8.onnx"
    export_onnx(model, spec, fp32)
    with torch.no_grad():
        torch_out = {
            n: t.numpy()
            for n, t in zip(model.output_names(), model(torch.from_numpy(x_check)), strict=True)
        }
    ort_fp32 = run_onnx(session(fp32), x_check)
    parity = {n: float(np.max(np.abs(torch_out[n] - ort_fp32[n]))) for n in torch_out}
    if max(parity.values()) > ORT_TOL:
        raise ExportError(
            f"torch and onnxruntime disagree by up to {max(parity.values()):.2e} in output "
            f"units (tolerance {ORT_TOL:g}): {parity}"
        )
    quantize_int8(fp32, int8, x_cal)
    return fp32, int8, parity, ort_fp32, run_onnx(session(int8), x_check)


def export(
    checkpoint: Path, data: Path, out: Path, *, frames: int = 300, int8_required: bool = True
) -> ExportResult:
    """Export ``checkpoint`` to ``out``/model.fp32.onnx and model.int8.onnx, with checks.
    An INT8 network off its FP32 one by more than the targets raises ExportError, unless
    ``int8_required`` is False: then ``export.json`` says so (``int8_within_target``) and
    `cropfollow model pack --precision auto` packs the FP32 one."""
    model, config, state = load_checkpoint(checkpoint)
    spec = InputSpec(config.model.input_width, config.model.input_height)
    out.mkdir(parents=True, exist_ok=True)
    val_rows, cal_rows = check_and_calibration_rows(data, config.seed, frames)
    val = load_frames(data, val_rows, spec)
    cal = load_frames(data, cal_rows, spec)
    x_val = to_input(torch.from_numpy(val.images), spec).numpy()
    x_cal = to_input(torch.from_numpy(cal.images), spec).numpy()

    sigma_scale = calibrate_sigma(model, x_val, val) if config.model.sigma else None
    fp32, int8, parity, ort_fp32, ort_int8 = onnx_pair(model, spec, out, x_val, x_cal)
    diff = {
        "heading_deg": float(np.mean(np.abs(ort_int8["heading_deg"] - ort_fp32["heading_deg"]))),
        "distance_ratio": float(
            np.mean(np.abs(ort_int8["distance_ratio"] - ort_fp32["distance_ratio"]))
        ),
    }
    int8_ok = (
        diff["heading_deg"] <= INT8_HEADING_TOL_DEG and diff["distance_ratio"] <= INT8_RATIO_TOL
    )
    report = {
        "checkpoint": str(checkpoint),
        "epoch": state.get("epoch"),
        "variant": config.model.variant,
        "sigma": config.model.sigma,
        "sigma_scale": sigma_scale,
        "input": spec.to_dict(),
        "input_name": INPUT_NAME,
        "outputs": [
            {"name": n, "unit": OUTPUT_UNITS[n][0], "description": OUTPUT_UNITS[n][1]}
            for n in model.output_names()
        ],
        "torch_vs_onnxruntime_max_abs": parity,
        "int8_vs_fp32_mean_l1": diff,
        "int8_within_target": int8_ok,
        "check_frames": len(val),
        "calibration_frames": len(cal),
        "training": _training_summary(config, state, data),
        "fp32_bytes": fp32.stat().st_size,
        "int8_bytes": int8.stat().st_size,
    }
    (out / "export.json").write_text(json.dumps(report, indent=2) + "\n")
    if not int8_ok and int8_required:
        raise ExportError(
            f"INT8 differs from FP32 by {diff['heading_deg']:.3f}° and {diff['distance_ratio']:.4f} mean L1 "
            f"(targets ≤ {INT8_HEADING_TOL_DEG}° and ≤ {INT8_RATIO_TOL}); FP32 export kept in {out}"
        )
    return ExportResult(fp32, int8, report)


def _training_summary(config: TrainConfig, state: dict[str, Any], data: Path) -> dict[str, Any]:
    return {
        "data": str(data),
        "config": config.to_dict(),
        "epochs_trained": state.get("epoch"),
        "validation_runs": state.get("val_runs", []),
        "final_metrics": state.get("metrics", {}),
    }
