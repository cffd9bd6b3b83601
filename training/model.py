"""The paper's perception CNN: ResNet-18, truncated before the average pool, and a small head.

ResNet-18 is defined here with torchvision's parameter names (``conv1``, ``bn1``,
``layer1.0.conv1``, ... ``layer4.1.bn2``), so ImageNet weights (``resnet18-f37072fd.pth``)
load by path without torchvision. The head follows the paper ("Perception Model"): an extra
convolution, a fully connected layer, dropout and the prediction layer.

Outputs are in physical units: the network predicts normalised values and the model scales
them (heading_deg = 30·ĥ, d = 0.5 + 0.25·r̂), so that ONNX consumers never see the
normalisation. With ``sigma=True`` each output also has a standard deviation σ (exp of a
predicted log σ, in the same units), trained with the heteroscedastic Gaussian negative
log-likelihood.

Variants: ``separate`` (two networks, one per output: the paper's best) and ``combined``
(one network, two outputs).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

HEADING_SCALE_DEG = 30.0  # target normalisation: heading / 30°
RATIO_CENTRE = 0.5
RATIO_SCALE = 0.25  # target normalisation: (d − 0.5) / 0.25
HEAD_CONV_CHANNELS = 64  # paper: "an additional convolutional layer"; width is ours
HEAD_FC_UNITS = 256  # paper: "a fully connected layer"; width is ours
DROPOUT = 0.5  # paper: "dropout"; rate is ours
OUTPUTS = ("heading_deg", "distance_ratio")
SIGMA_OUTPUTS = ("heading_sigma_deg", "distance_ratio_sigma")


@dataclass(frozen=True)
class ModelConfig:
    variant: str = "separate"  # separate | combined
    input_width: int = 320
    input_height: int = 240
    sigma: bool = False

    def __post_init__(self) -> None:
        if self.variant not in ("separate", "combined"):
            raise ValueError(f"model variant must be separate or combined, got {self.variant!r}")
        if self.input_width < 16 or self.input_height < 16:
            raise ValueError(
                f"input size {self.input_width}x{self.input_height} is too small (≥ 16x16)"
            )

    def trunk_cells(self) -> tuple[int, int]:
        """(width, height) of the trunk's output: five stride-2 stages, each ⌈n / 2⌉."""
        w, h = self.input_width, self.input_height
        for _ in range(5):
            w, h = (w + 1) // 2, (h + 1) // 2
        return w, h

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Trunk(nn.Module):
    """torchvision's resnet18 up to (not including) the average pool: stride 32, 512 channels."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


class RowNet(nn.Module):
    """One trunk and head predicting ``outputs`` normalised values (and their log σ)."""

    def __init__(self, config: ModelConfig, outputs: int) -> None:
        super().__init__()
        self.outputs = outputs
        self.sigma = config.sigma
        self.trunk = ResNet18Trunk()
        self.head_conv = nn.Sequential(
            nn.Conv2d(512, HEAD_CONV_CHANNELS, 3, 1, 1),
            nn.BatchNorm2d(HEAD_CONV_CHANNELS),
            nn.ReLU(inplace=True),
        )
        cw, ch = config.trunk_cells()
        cells = cw * ch
        self.head_fc = nn.Sequential(
            nn.Flatten(),
            nn.Linear(HEAD_CONV_CHANNELS * cells, HEAD_FC_UNITS),
            nn.ReLU(inplace=True),
            nn.Dropout(DROPOUT),
        )
        self.predict = nn.Linear(HEAD_FC_UNITS, outputs * (2 if config.sigma else 1))
        nn.init.zeros_(self.predict.bias)
        nn.init.normal_(self.predict.weight, std=1e-3)

    def forward(self, x: Tensor) -> Tensor:
        return self.predict(self.head_fc(self.head_conv(self.trunk(x))))


class PerceptionModel(nn.Module):
    """Image (N, 3, H, W), normalised → heading_deg, distance_ratio (and σ of each)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        if config.variant == "separate":
            self.heading_net = RowNet(config, 1)
            self.distance_net = RowNet(config, 1)
        else:
            self.net = RowNet(config, 2)
        # σ calibration (heading, d), set at export from held-out errors; not a trained weight
        self.register_buffer("sigma_scale", torch.ones(2), persistent=False)

    def normalised(self, x: Tensor) -> tuple[Tensor, Tensor | None]:
        """(N, 2) normalised predictions and (N, 2) log σ (None without σ)."""
        if self.config.variant == "separate":
            h, d = self.heading_net(x), self.distance_net(x)
            mean = torch.cat([h[:, :1], d[:, :1]], dim=1)
            log_sigma = torch.cat([h[:, 1:2], d[:, 1:2]], dim=1) if self.config.sigma else None
        else:
            out = self.net(x)
            mean = out[:, :2]
            log_sigma = out[:, 2:4] if self.config.sigma else None
        return mean, log_sigma

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        mean, log_sigma = self.normalised(x)
        heading = mean[:, 0] * HEADING_SCALE_DEG
        ratio = RATIO_CENTRE + mean[:, 1] * RATIO_SCALE
        if log_sigma is None:
            return heading, ratio
        sigma = torch.exp(log_sigma.clamp(-7.0, 5.0)) * self.sigma_scale
        return heading, ratio, sigma[:, 0] * HEADING_SCALE_DEG, sigma[:, 1] * RATIO_SCALE

    def output_names(self) -> tuple[str, ...]:
        return OUTPUTS + (SIGMA_OUTPUTS if self.config.sigma else ())


def normalise_targets(heading_deg: Tensor, ratio: Tensor) -> Tensor:
    return torch.stack(
        [heading_deg / HEADING_SCALE_DEG, (ratio - RATIO_CENTRE) / RATIO_SCALE], dim=1
    )


def load_imagenet_trunk(model: PerceptionModel, path: str | Path) -> int:
    """Load torchvision ResNet-18 ImageNet weights into every trunk; returns tensors loaded."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or "conv1.weight" not in state:
        raise ValueError(f"{path} is not a torchvision ResNet-18 state dict (no conv1.weight)")
    trunk_state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    loaded = 0
    for trunk in [m for m in model.modules() if isinstance(m, ResNet18Trunk)]:
        missing, unexpected = trunk.load_state_dict(trunk_state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{path} does not match ResNet-18: missing {missing[:3]}, unexpected {unexpected[:3]}"
            )
        loaded += len(trunk_state)
    return loaded
