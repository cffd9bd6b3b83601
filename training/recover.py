"""A trainable checkpoint from a model package: fine-tune the network a robot runs when only
its package is at hand (the training run's checkpoint lost, or made by someone else).

The package holds an ONNX graph, usually INT8 (QDQ): each convolution's weights are int8
with a scale per output channel, and the exporter folded every batch norm into the
convolution before it (W_f = γ/√(σ²+ε)·W, b_f = β + γ/√(σ²+ε)·(b − μ)). Recovery
dequantises the weights into ``training.model.PerceptionModel`` and puts a batch norm back
behind each convolution that is an identity on the data it will be trained on: with the
per-channel mean m and variance v of W_f·x over FRAMES,

    running_mean = m, running_var = v, γ = √(v + ε), β = m + b_f

so that in eval mode BN(W_f·x) = W_f·x + b_f exactly, and in train mode (batch statistics ≈
m, v) nearly so; the network trains on from where the package left it instead of from
batch norms that first undo what it learned. The σ calibration (``sigma_scale``) is read
back by comparing the two networks' σ outputs. The result is checked: the recovered
network must give the package's outputs within ``MAX_HEADING_L1_DEG`` / ``MAX_RATIO_L1``
mean L1 on FRAMES (the gap is the package's activation quantisation), or recovery fails.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cropfollow.modelpack import Package
from cropfollow.preprocess import InputSpec
from training.data import load_frames, read_labels, to_input
from training.export import run_onnx, session
from training.model import ModelConfig, PerceptionModel
from training.train import TrainConfig

# The recovered network vs the package on the same frames, mean L1. The package's INT8
# activations differ from float ones by ~0.1° and ~0.002 (export.json's int8_vs_fp32, the
# DESIGN.md targets); a mapping error is degrees off, so these catch it with room to spare.
MAX_HEADING_L1_DEG = 0.3
MAX_RATIO_L1 = 0.01
STAT_FRAMES = 256  # frames for the batch-norm statistics and the check
VAR_FLOOR = 1e-6  # a channel that never varies on FRAMES keeps a unit-scale batch norm
BN_EPS = 1e-5  # torch.nn.BatchNorm2d's default
BATCH_FOR_TRAIN_MODE = 32  # a training batch (cropfollow train's default batch size)


class RecoveryError(ValueError):
    """A package whose network cannot be turned back into a checkpoint; says why."""


@dataclass(frozen=True)
class Recovered:
    model: PerceptionModel
    config: TrainConfig
    heading_l1_deg: float  # recovered vs package, mean L1 on the check frames
    ratio_l1: float
    train_mode_heading_l1_deg: float  # the same with batch norms on batch statistics
    frames: int

    def checkpoint(self, package: Package) -> dict[str, Any]:
        """A checkpoint ``cropfollow train --init-checkpoint`` and ``model export`` read."""
        m = package.manifest
        return {
            "model": self.model.state_dict(),
            "config": self.config.to_dict(),
            "epoch": 0,
            "metrics": {},
            "recovered_from": {
                "name": m.name,
                "version": m.version,
                "sha256": m.files[m.network].sha256,
                "heading_l1_deg": self.heading_l1_deg,
                "ratio_l1": self.ratio_l1,
            },
        }


def _module_name(node_name: str) -> str:
    """'/net/trunk/layer4/layer4.1/conv1/Conv' → 'net.trunk.layer4.1.conv1': torch's ONNX
    scope names nest each child's name under its parent's ('layer4' / 'layer4.1')."""
    parts = [p for p in node_name.split("/") if p][:-1]
    names: list[str] = []
    for i, part in enumerate(parts):
        parent = parts[i - 1] if i else ""
        names.append(part[len(parent) + 1 :] if parent and part.startswith(parent + ".") else part)
    return ".".join(names)


def _constants(graph: Any) -> dict[str, np.ndarray]:
    """Every initializer, and every DequantizeLinear of initializers, as float arrays."""
    from onnx import numpy_helper

    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    for node in graph.node:
        if node.op_type != "DequantizeLinear" or not all(n in values for n in node.input):
            continue
        q = values[node.input[0]].astype(np.float64)
        scale = values[node.input[1]].astype(np.float64)
        zero = values[node.input[2]].astype(np.float64) if len(node.input) > 2 else np.zeros(1)
        axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
        if scale.ndim == 1 and scale.size > 1:
            shape = [1] * q.ndim
            shape[axis] = -1
            scale, zero = scale.reshape(shape), zero.reshape(shape)
        values[node.output[0]] = ((q - zero) * scale).astype(np.float32)
    return values


def _conv_bn_pairs(model: PerceptionModel) -> dict[str, nn.BatchNorm2d]:
    """Each convolution's name → the batch norm that follows it in the forward pass."""
    modules = dict(model.named_modules())
    pairs: dict[str, nn.BatchNorm2d] = {}
    for name, module in modules.items():
        if not isinstance(module, nn.Conv2d):
            continue
        parent, _, leaf = name.rpartition(".")
        if leaf.startswith("conv"):  # conv1 → bn1, conv2 → bn2
            bn_name = f"{parent}.bn{leaf[4:]}" if parent else f"bn{leaf[4:]}"
        else:  # a Sequential's index: downsample.0 → downsample.1, head_conv.0 → head_conv.1
            bn_name = f"{parent}.{int(leaf) + 1}"
        bn = modules.get(bn_name)
        if not isinstance(bn, nn.BatchNorm2d):
            raise RecoveryError(f"the model has no batch norm after {name} (looked for {bn_name})")
        pairs[name] = bn
    return pairs


def _model_config(package: Package) -> tuple[ModelConfig, TrainConfig]:
    m = package.manifest
    outputs = [o.name for o in m.outputs]
    if m.variant not in ("separate", "combined"):
        raise RecoveryError(
            f"{m.name} {m.version} is a {m.variant!r} network; recovery knows separate and combined"
        )
    sigma = "heading_sigma_deg" in outputs
    spec = InputSpec.from_dict(m.input)
    model_config = ModelConfig(m.variant, spec.width, spec.height, sigma)
    saved = (m.training or {}).get("config")
    base = TrainConfig.from_dict(saved) if isinstance(saved, dict) else TrainConfig("", "")
    return model_config, dataclasses.replace(base, model=model_config)


def _load_weights(model: PerceptionModel, graph: Any) -> dict[str, np.ndarray]:
    """Copy every Conv and Gemm's weights into MODEL; returns the folded conv biases."""
    values = _constants(graph)
    modules = dict(model.named_modules())
    biases: dict[str, np.ndarray] = {}
    loaded: set[str] = set()
    for node in graph.node:
        if node.op_type not in ("Conv", "Gemm"):
            continue
        name = _module_name(node.name)
        module = modules.get(name)
        kind = nn.Conv2d if node.op_type == "Conv" else nn.Linear
        if not isinstance(module, kind):
            raise RecoveryError(
                f"the package's {node.op_type} {node.name!r} has no {kind.__name__} {name!r} in "
                f"the {model.config.variant} model: not a CropFollow perception network"
            )
        missing = [n for n in node.input[1:] if n not in values]
        if missing:
            raise RecoveryError(f"{node.name}: weights {missing} are not constants in the graph")
        weight = values[node.input[1]]
        if node.op_type == "Gemm" and not any(
            a.name == "transB" and a.i == 1 for a in node.attribute
        ):
            weight = weight.T
        if tuple(weight.shape) != tuple(module.weight.shape):
            raise RecoveryError(
                f"{node.name}: weights {tuple(weight.shape)} do not fit {name} "
                f"{tuple(module.weight.shape)} (a network for another input size or variant)"
            )
        bias = values[node.input[2]] if len(node.input) > 2 else np.zeros(weight.shape[0])
        with torch.no_grad():
            module.weight.copy_(torch.from_numpy(np.array(weight, dtype=np.float32)))
            if isinstance(module, nn.Linear):
                module.bias.copy_(torch.from_numpy(bias.astype(np.float32)))
            elif module.bias is not None:
                module.bias.zero_()  # the folded bias goes to the batch norm's β
        if isinstance(module, nn.Conv2d):
            biases[name] = bias.astype(np.float32)
        loaded.add(name)
    expected = {n for n, m in modules.items() if isinstance(m, nn.Conv2d | nn.Linear)}
    if loaded != expected:
        raise RecoveryError(
            f"the package's graph lacks layers the model has: {sorted(expected - loaded)[:4]}"
        )
    return biases


@torch.no_grad()
def _unfold_batch_norms(
    model: PerceptionModel, biases: dict[str, np.ndarray], x: torch.Tensor
) -> None:
    pairs = _conv_bn_pairs(model)
    # First the folded network exactly: each batch norm adds the folded bias and nothing else.
    for name, bn in pairs.items():
        bn.eps = BN_EPS
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - BN_EPS)
        bn.weight.fill_(1.0)
        bn.bias.copy_(torch.from_numpy(biases[name]))
    model.eval()
    stats: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    modules = dict(model.named_modules())
    hooks = [
        modules[name].register_forward_hook(
            lambda _m, _i, out, name=name: stats.__setitem__(
                name,
                (out.double().mean(dim=(0, 2, 3)), out.double().var(dim=(0, 2, 3), unbiased=False)),
            )
        )
        for name in pairs
    ]
    try:
        model(x)
    finally:
        for h in hooks:
            h.remove()
    for name, bn in pairs.items():
        mean, var = stats[name]
        var = var.clamp(min=VAR_FLOOR)
        bn.running_mean.copy_(mean.float())
        bn.running_var.copy_(var.float())
        bn.weight.copy_(torch.sqrt(var + BN_EPS).float())
        bn.bias.copy_((mean + torch.from_numpy(biases[name]).double()).float())


def _outputs(model: PerceptionModel, x: torch.Tensor) -> dict[str, np.ndarray]:
    with torch.no_grad():
        return {n: t.numpy() for n, t in zip(model.output_names(), model(x), strict=True)}


def recover(package: Package, data: Path, *, frames: int = STAT_FRAMES) -> Recovered:
    """PACKAGE's network as a ``PerceptionModel``, batch norms set from DATA's frames."""
    import onnx

    model_config, config = _model_config(package)
    spec = InputSpec.from_dict(package.manifest.input)
    rows = read_labels(data)
    if not rows:
        raise RecoveryError(f"{data}/labels.csv lists no frames")
    rng = np.random.default_rng(0)
    picked = sorted(rng.choice(len(rows), min(frames, len(rows)), replace=False))
    images = load_frames(data, [rows[i] for i in picked], spec).images
    x = to_input(torch.from_numpy(images), spec)

    model = PerceptionModel(model_config)
    graph = onnx.load_from_string(package.network_bytes()).graph
    biases = _load_weights(model, graph)
    _unfold_batch_norms(model, biases, x)

    theirs = run_onnx(session(package.network_bytes()), x.numpy())
    if model_config.sigma:  # the σ calibration the exporter baked in
        model.sigma_scale.fill_(1.0)
        ours = _outputs(model, x)
        scale = [
            float(np.median(theirs[n] / np.maximum(ours[n], 1e-12)))
            for n in ("heading_sigma_deg", "distance_ratio_sigma")
        ]
        model.sigma_scale.copy_(torch.tensor(scale))
    ours = _outputs(model, x)
    h = float(np.mean(np.abs(ours["heading_deg"] - theirs["heading_deg"])))
    d = float(np.mean(np.abs(ours["distance_ratio"] - theirs["distance_ratio"])))
    if h > MAX_HEADING_L1_DEG or d > MAX_RATIO_L1:
        raise RecoveryError(
            f"the recovered network differs from the package by {h:.3f}° and {d:.4f} mean L1 "
            f"on {len(x)} frames (at most {MAX_HEADING_L1_DEG}° and {MAX_RATIO_L1}): the "
            "package's graph is not one this recovery understands"
        )
    # Train mode as fine-tuning starts it: batch norms on batch statistics (of a copy: train
    # mode updates running statistics), dropout off so that only the batch norms differ.
    probe = copy.deepcopy(model)
    for m in probe.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.train()
    batch = x[: min(len(x), BATCH_FOR_TRAIN_MODE)]
    h_train = float(
        np.mean(np.abs(_outputs(probe, batch)["heading_deg"] - ours["heading_deg"][: len(batch)]))
    )
    return Recovered(model, config, h, d, h_train, len(x))
