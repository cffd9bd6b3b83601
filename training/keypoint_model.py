"""The keypoint model family: ResNet-18 → three row keypoints as 1-D heatmaps, decoded by geometry.

The trunk is the paper's (``training.model.ResNet18Trunk``, torchvision's names) and so is the
head up to its fully connected layer (``RowNet``'s ``head_conv`` and ``head_fc``), so a
regression checkpoint's trunk and head start this model. The prediction layer gives, for each
of the six keypoint coordinates (``cropfollow.keypoints.KEYPOINT_COORDS``), logits over bins of
``BIN_PX`` input pixels: a 1-D heatmap per coordinate (SimCC's coordinate classification).
1-D heatmaps rather than a 2-D map because a row's bottom crossing is often outside the frame:
the x bins span one frame width beyond each side, the y bins half a height above and below.

Decoding is in the graph, so the ONNX network outputs pixels: the softmax's mean is the
sub-pixel coordinate and its standard deviation the coordinate's σ (times a calibration factor
set at export from held-out errors, as the regression family's σ). φ and d come from the
keypoints outside the network, with the robot's calibration (``cropfollow.keypoints``).

Training loss per coordinate: cross-entropy against a Gaussian of ``TARGET_SIGMA_BINS`` around
the label (label smoothing, as SimCC) plus ``L1_WEIGHT`` × the L1 error of the mean in pixels,
which removes the bias the softmax's tails give the mean.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 — the usual name
from torch import Tensor, nn

from cropfollow.keypoints import KEYPOINT_OUTPUTS, KEYPOINT_SIGMA_OUTPUTS
from training.model import ModelConfig, RowNet

BIN_PX = 0.5  # heatmap bin, in input pixels: sub-pixel labels at 160x120 (SimCC splits 2x)
X_SPAN_WIDTHS = (-1.0, 2.0)  # x bins from one frame width left of the frame to one right
Y_SPAN_HEIGHTS = (-0.5, 1.5)  # y bins from half a height above the frame to half below
TARGET_SIGMA_BINS = 2.0  # label smoothing: a Gaussian of 1 input pixel
L1_WEIGHT = 0.05  # per pixel of mean error, against a cross-entropy of a few nats
SIGMA_FLOOR_PX = 0.1  # no keypoint is known better than this (the bin is 0.5 px)


@dataclass(frozen=True)
class KeypointConfig:
    input_width: int = 160
    input_height: int = 120

    def __post_init__(self) -> None:
        if self.input_width < 16 or self.input_height < 16:
            raise ValueError(
                f"input size {self.input_width}x{self.input_height} is too small (≥ 16x16)"
            )

    def trunk_config(self) -> ModelConfig:
        return ModelConfig("combined", self.input_width, self.input_height, sigma=False)

    def x_bins(self) -> Tensor:
        lo, hi = (s * self.input_width for s in X_SPAN_WIDTHS)
        return torch.arange(lo, hi, BIN_PX, dtype=torch.float32)

    def y_bins(self) -> Tensor:
        lo, hi = (s * self.input_height for s in Y_SPAN_HEIGHTS)
        return torch.arange(lo, hi, BIN_PX, dtype=torch.float32)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class KeypointModel(nn.Module):
    """Image (N, 3, H, W), normalised → six keypoint coordinates (px) and their σ (px)."""

    family = "keypoints"

    def __init__(self, config: KeypointConfig) -> None:
        super().__init__()
        self.config = config
        xb, yb = config.x_bins(), config.y_bins()
        self.nx, self.ny = len(xb), len(yb)
        # RowNet's trunk and head; its prediction layer gives the 3 × (nx + ny) logits
        outputs = 3 * (self.nx + self.ny)
        self.net = RowNet(config.trunk_config(), outputs)
        self.register_buffer("x_bins", xb, persistent=False)
        self.register_buffer("y_bins", yb, persistent=False)
        # σ calibration per coordinate, set at export from held-out errors; not a trained weight
        self.register_buffer("sigma_scale", torch.ones(6), persistent=False)

    def logits(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 3, nx) x logits and (N, 3, ny) y logits of the three keypoints."""
        out = self.net(x)
        n = out.shape[0]
        xl = out[:, : 3 * self.nx].reshape(n, 3, self.nx)
        yl = out[:, 3 * self.nx :].reshape(n, 3, self.ny)
        return xl, yl

    def decode_logits(self, xl: Tensor, yl: Tensor) -> tuple[Tensor, Tensor]:
        """(N, 6) coordinates and (N, 6) σ, ordered as KEYPOINT_COORDS."""
        px = F.softmax(xl, dim=-1)
        py = F.softmax(yl, dim=-1)
        mx = (px * self.x_bins).sum(-1)
        my = (py * self.y_bins).sum(-1)
        vx = (px * (self.x_bins - mx.unsqueeze(-1)) ** 2).sum(-1)
        vy = (py * (self.y_bins - my.unsqueeze(-1)) ** 2).sum(-1)
        mean = torch.stack([mx, my], dim=-1).reshape(-1, 6)
        sigma = torch.sqrt(torch.stack([vx, vy], dim=-1).reshape(-1, 6) + SIGMA_FLOOR_PX**2)
        return mean, sigma * self.sigma_scale

    def forward(self, x: Tensor) -> tuple[Tensor, ...]:
        mean, sigma = self.decode_logits(*self.logits(x))
        return tuple(mean[:, i] for i in range(6)) + tuple(sigma[:, i] for i in range(6))

    def output_names(self) -> tuple[str, ...]:
        return KEYPOINT_OUTPUTS + KEYPOINT_SIGMA_OUTPUTS


def keypoint_loss(
    model: KeypointModel, xl: Tensor, yl: Tensor, target_px: Tensor, valid: Tensor
) -> Tensor:
    """Cross-entropy to a Gaussian target plus L1 of the mean; ``valid`` (N, 6) masks
    coordinates outside the bins (they teach nothing but the edge bin)."""
    n = xl.shape[0]
    t = target_px.reshape(n, 3, 2)
    v = valid.reshape(n, 3, 2).float()
    total = xl.new_zeros(())
    for logits, bins, tt, vv in (
        (xl, model.x_bins, t[..., 0], v[..., 0]),
        (yl, model.y_bins, t[..., 1], v[..., 1]),
    ):
        d = (bins.view(1, 1, -1) - tt.unsqueeze(-1)) / (BIN_PX * TARGET_SIGMA_BINS)
        target = torch.softmax(-0.5 * d**2, dim=-1)
        logp = F.log_softmax(logits.float(), dim=-1)
        ce = -(target * logp).sum(-1)
        mean = (logp.exp() * bins).sum(-1)
        l1 = (mean - tt).abs()
        total = total + ((ce + L1_WEIGHT * l1) * vv).sum()
    return total / v.sum().clamp(min=1.0)


def load_trunk_from_regression(model: KeypointModel, state: dict[str, Tensor]) -> int:
    """Start from a regression checkpoint of the ``combined`` variant: its trunk and its head
    up to the fully connected layer (the prediction layer differs). Returns tensors loaded."""
    take = {
        k[len("net.") :]: v
        for k, v in state.items()
        if k.startswith("net.") and not k.startswith("net.predict.")
    }
    if not take:
        raise ValueError(
            "the checkpoint has no combined-variant network (net.*): start keypoints from a "
            "`--model combined` checkpoint or from ImageNet weights"
        )
    own = model.net.state_dict()
    mismatched = [k for k, v in take.items() if k in own and own[k].shape != v.shape]
    if mismatched:
        raise ValueError(
            f"the checkpoint's {mismatched[0]} has another shape: it was trained at another "
            "input size; start from one trained at this model's input size"
        )
    missing, unexpected = model.net.load_state_dict(take, strict=False)
    if unexpected or [m for m in missing if not m.startswith("predict.")]:
        raise ValueError(
            f"checkpoint does not match: missing {missing[:3]}, extra {unexpected[:3]}"
        )
    return len(take)
