"""Turn an export folder (``export.json`` + ONNX files) into a signed model package."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

from cropfollow.modelpack import PackageError, load_private_key, pack

ARCHITECTURE = "resnet18-trunk+conv-fc-dropout (paper, Perception Model)"


def manifest_fields(
    export: dict[str, Any],
    *,
    name: str,
    version: str,
    precision: str,
    network: str,
    metrics: dict[str, Any],
) -> dict[str, Any]:
    return {
        "name": name,
        "version": version,
        "created_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "architecture": ARCHITECTURE,
        "variant": export["variant"],
        "precision": precision,
        "network": network,
        "input": export["input"],
        "input_name": export["input_name"],
        "outputs": export["outputs"],
        "training": export["training"],
        "metrics": {
            **metrics,
            "int8_vs_fp32_mean_l1": export["int8_vs_fp32_mean_l1"],
            "torch_vs_onnxruntime_max_abs": export["torch_vs_onnxruntime_max_abs"],
        },
    }


def pack_export(
    export_dir: Path,
    key_path: Path,
    *,
    name: str,
    version: str,
    precision: str = "int8",
    metrics_path: Path | None = None,
) -> bytes:
    report_path = export_dir / "export.json"
    if not report_path.is_file():
        raise PackageError(f"{export_dir} has no export.json; run `cropfollow model export` first")
    export = json.loads(report_path.read_text())
    network = "model.int8.onnx" if precision == "int8" else "model.fp32.onnx"
    if not (export_dir / network).is_file():
        raise PackageError(f"{export_dir / network} is missing")
    if precision == "int8" and not export.get("int8_within_target", False):
        raise PackageError(
            "the INT8 export missed its accuracy target against FP32; pack --precision fp32 instead"
        )
    metrics: dict[str, Any] = {}
    if metrics_path is not None:
        metrics = json.loads(metrics_path.read_text())
    fields = manifest_fields(
        export, name=name, version=version, precision=precision, network=network, metrics=metrics
    )
    return pack(fields, {network: (export_dir / network).read_bytes()}, load_private_key(key_path))
