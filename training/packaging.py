"""Turn an export folder (``export.json`` + ONNX files) into a signed model package, with
the package's own test vectors (a few validation frames and the outputs the packed network
gives on them) that the robot's self-test reproduces before the model may steer."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

import numpy as np

from cropfollow.modelpack import (
    Manifest,
    Package,
    PackageError,
    SelfTestVectors,
    encode_test_vector,
    load_private_key,
    pack,
)
from cropfollow.preprocess import InputSpec, normalise

ARCHITECTURE = "resnet18-trunk+conv-fc-dropout (paper, Perception Model)"
ARCHITECTURE_BY_FAMILY = {
    "regression": ARCHITECTURE,
    "keypoints": "resnet18-trunk+conv-fc-dropout + 1-D keypoint heatmaps (docs/perception.md)",
}
# Test vectors: the frames with the extreme heading and ratio among a few validation frames,
# so a network that gives constants or mirrors φ → −φ misses them by far more than tolerance.
VECTOR_CANDIDATE_FRAMES = 48
# Tolerance by output unit: DESIGN.md's INT8 vs FP32 targets (0.1°, 0.005 ratio), which a
# CPU with other vector instructions running the same graph stays far within.
TOLERANCE_BY_UNIT = {"deg": 0.1, "1": 0.005, "px": 0.1}
# A keypoint network's pixels: 0.1 px is about 0.1° of heading at 160x120 (fx ≈ 66 px: a
# vanishing point moved by fx·tan 0.1° ≈ 0.12 px), the same budget as the regression outputs.
# The frames that span a family's outputs: the extremes of these two.
VECTOR_SPAN_OUTPUTS = {
    "regression": ("heading_deg", "distance_ratio"),
    "keypoints": ("vp_x_px", "left_x_px"),
}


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
        "architecture": ARCHITECTURE_BY_FAMILY[export.get("family", "regression")],
        "variant": export["variant"],
        "family": export.get("family", "regression"),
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


def make_test_vectors(
    session: Any, fields: dict[str, Any], frames_rgb: np.ndarray
) -> SelfTestVectors:
    """The vectors for the network of ``session`` (an onnxruntime InferenceSession) from
    candidate RGB uint8 frames (N, H, W, 3) at its input size: the frames with the lowest
    and highest heading and ratio (at most four, distinct), with every output the network
    gives on them, its input computed as the robot computes it."""
    spec = InputSpec.from_dict(fields["input"])
    units = {o["name"]: o["unit"] for o in fields["outputs"]}
    unknown = sorted(n for n, u in units.items() if u not in TOLERANCE_BY_UNIT)
    if unknown:
        raise PackageError(
            f"no self-test tolerance for the output(s) {', '.join(unknown)} (units "
            f"{', '.join(units[n] for n in unknown)}); known units: {', '.join(TOLERANCE_BY_UNIT)}"
        )
    names = [o.name for o in session.get_outputs()]
    outs: list[dict[str, float]] = []
    for frame in frames_rgb:
        values = session.run(names, {fields["input_name"]: normalise(frame, spec)[None]})
        outs.append({n: float(v.reshape(-1)[0]) for n, v in zip(names, values, strict=True)})
    picks: list[int] = []
    for key in VECTOR_SPAN_OUTPUTS[fields.get("family", "regression")]:
        column = [o[key] for o in outs]
        for i in (int(np.argmin(column)), int(np.argmax(column))):
            if i not in picks:
                picks.append(i)
    return SelfTestVectors(
        tolerance={n: TOLERANCE_BY_UNIT[u] for n, u in units.items()},
        vectors=[encode_test_vector(frames_rgb[i], {n: outs[i][n] for n in units}) for i in picks],
    )


def candidate_frames(export: dict[str, Any], data: Path | None) -> np.ndarray:
    """A few validation frames of ``data`` (default: the data the export was trained on) as
    RGB uint8 at the network's input size."""
    from training.data import load_frames, read_labels, split_by_run

    training = export.get("training", {})
    root = Path(training["data"]) if data is None and "data" in training else data
    if root is None or not (root / "labels.csv").is_file():
        raise PackageError(
            f"the test vectors need frames: {root} is not a dataset folder (no labels.csv); "
            "pass --data DIR, a dataset made by `cropfollow sim dataset`"
        )
    rows = read_labels(root)
    _, val_rows = split_by_run(rows, int(training.get("config", {}).get("seed", 0)))
    rows = val_rows or rows
    rng = np.random.default_rng(0)
    take = sorted(rng.choice(len(rows), min(VECTOR_CANDIDATE_FRAMES, len(rows)), replace=False))
    return load_frames(root, [rows[i] for i in take], InputSpec.from_dict(export["input"])).images


def _read_export(export_dir: Path, precision: str, fp32_hint: str) -> tuple[dict[str, Any], str]:
    """An export folder's report and the file name of its network at ``precision``, checked:
    the report and the network exist, and an INT8 network met its accuracy target."""
    report_path = export_dir / "export.json"
    if not report_path.is_file():
        raise PackageError(f"{export_dir} has no export.json; run `cropfollow model export` first")
    export = json.loads(report_path.read_text())
    network = "model.int8.onnx" if precision == "int8" else "model.fp32.onnx"
    if not (export_dir / network).is_file():
        raise PackageError(f"{export_dir / network} is missing")
    if precision == "int8" and not export.get("int8_within_target", False):
        raise PackageError(f"the INT8 export missed its accuracy target against FP32; {fp32_hint}")
    return export, network


def _io_mismatch(manifest: Manifest, other: dict[str, Any]) -> tuple[str, Any, Any] | None:
    """The first of input, input name and outputs in which ``other`` (an export's report or
    a new package's fields) differs from ``manifest``: (field, manifest's, other's)."""
    ours = {
        "input": manifest.input,
        "input_name": manifest.input_name,
        "outputs": manifest.model_dump()["outputs"],
    }
    for field, want in ours.items():
        if other[field] != want:
            return field, want, other[field]
    return None


def pack_export(
    export_dir: Path,
    key_path: Path,
    *,
    name: str,
    version: str,
    precision: str = "int8",
    metrics_path: Path | None = None,
    data: Path | None = None,
    one_row: bool = False,
    one_row_from: Package | None = None,
) -> bytes:
    """The signed package of an export. ``one_row``: declare in the manifest's training
    record that the network was trained on frames with a row missing and its answers from
    one row were measured, so the agent follows one row where the other is not seen
    (robot_agent.agent; docs/perception.md, "Following one row"). ``one_row_from``: a
    package whose one-row network (and its test vectors and training record) the new
    package carries too, e.g. the shipped one's beside a fine-tuned main network."""
    export, network = _read_export(export_dir, precision, "pack --precision fp32 instead")
    metrics: dict[str, Any] = {}
    if metrics_path is not None:
        metrics = json.loads(metrics_path.read_text())
    fields = manifest_fields(
        export, name=name, version=version, precision=precision, network=network, metrics=metrics
    )
    if one_row:
        fields["training"] = {**fields["training"], "one_row": True}
    from training.export import session

    network_bytes = (export_dir / network).read_bytes()
    fields["test_vectors"] = make_test_vectors(
        session(network_bytes, threads=1), fields, candidate_frames(export, data)
    ).model_dump()
    files = {network: network_bytes}
    if one_row_from is not None:
        _carry_one_row_network(one_row_from, fields, files)
    return pack(fields, files, load_private_key(key_path))


def _carry_one_row_network(
    source: Package, fields: dict[str, Any], files: dict[str, bytes]
) -> None:
    """Put ``source``'s one-row network, its test vectors and training record into a new
    package's ``fields`` and ``files``; it must be fed and read as the new main network is."""
    m = source.manifest
    one_row = source.one_row_network_bytes()
    if m.one_row_network is None or one_row is None:
        raise PackageError(f"{m.version} has no one-row network to carry")
    if m.one_row_test_vectors is None:
        raise PackageError(f"{m.version}'s one-row network has no test vectors to carry")
    mismatch = _io_mismatch(m, fields)
    if mismatch is not None:
        field, want, got = mismatch
        raise PackageError(
            f"{m.version}'s {field} is not the export's ({want!r} against {got!r}): its "
            "one-row network must be fed and read as the new one is"
        )
    if m.one_row_network in files:
        raise PackageError(f"the one-row network's file {m.one_row_network} is the main network's")
    fields["one_row_network"] = m.one_row_network
    fields["one_row_test_vectors"] = m.one_row_test_vectors.model_dump()
    fields["training"] = {
        **fields["training"],
        "one_row_network": {
            **m.training.get("one_row_network", {}),
            "carried_from": m.version,
        },
    }
    files[m.one_row_network] = one_row


ONE_ROW_NETWORK_FILE = {"int8": "one_row.int8.onnx", "fp32": "one_row.fp32.onnx"}


def add_one_row_network(
    base: Package,
    export_dir: Path,
    key_path: Path,
    *,
    version: str,
    precision: str = "int8",
    data: Path | None = None,
) -> bytes:
    """A new package, signed with ``key_path``: ``base``'s network, manifest and test vectors,
    and the export's network as its one-row network (``Manifest.one_row_network``), run
    only on the frames where the main network's result sees one row with the canopy open
    (robot_agent.perception; docs/perception.md, "Following one row"). The export must take
    the same input and give the same outputs as ``base``'s network; its own test vectors are
    made from validation frames of ``data`` (default: the export's training data), and the
    main network's too where ``base`` has none."""
    m = base.manifest
    if m.one_row_network is not None:
        raise PackageError(
            f"{m.version} already has a one-row network ({m.one_row_network}); add one to a "
            "package without"
        )
    if m.family != "regression":
        raise PackageError(
            f"a one-row network goes with a regression package; {m.version} is {m.family}"
        )
    export, network = _read_export(export_dir, precision, "use --precision fp32")
    mismatch = _io_mismatch(m, export)
    if mismatch is not None:
        field, want, got = mismatch
        raise PackageError(
            f"the export's {field} is not the package's ({got!r} against {want!r}): the "
            "one-row network must be fed and read as the main one is"
        )
    if export.get("family", "regression") != "regression":
        raise PackageError("the one-row network must be a regression network (φ, d and σ)")
    from training.export import session

    one_row_bytes = (export_dir / network).read_bytes()
    fields = m.model_dump(exclude={"files", "signer"})
    fields = {k: v for k, v in fields.items() if v is not None}
    fields["version"] = version
    fields["created_utc"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    fields["one_row_network"] = ONE_ROW_NETWORK_FILE[precision]
    fields["training"] = {
        **m.training,
        "base_version": m.version,
        "one_row_network": {
            "precision": precision,
            "training": export["training"],
            "int8_vs_fp32_mean_l1": export.get("int8_vs_fp32_mean_l1"),
        },
    }
    frames = candidate_frames(export, data)
    if m.test_vectors is None:
        # a package from before test vectors (sim-0.2): the new one has them for both
        # networks, so that the robot's self-test can pass it
        fields["test_vectors"] = make_test_vectors(
            session(base.network_bytes(), threads=1), fields, frames
        ).model_dump()
    fields["one_row_test_vectors"] = make_test_vectors(
        session(one_row_bytes, threads=1), fields, frames
    ).model_dump()
    files = dict(base.files)
    files[fields["one_row_network"]] = one_row_bytes
    return pack(fields, files, load_private_key(key_path))
