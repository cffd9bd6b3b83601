"""The network: torchvision parameter names, ImageNet loading by path, variants and outputs."""

from __future__ import annotations

import pytest
import torch

from training.model import ModelConfig, PerceptionModel, ResNet18Trunk, load_imagenet_trunk

# A sample of torchvision resnet18's state-dict keys (torchvision.models.resnet18().state_dict()).
TORCHVISION_KEYS = [
    "conv1.weight",
    "bn1.weight",
    "bn1.running_mean",
    "bn1.num_batches_tracked",
    "layer1.0.conv1.weight",
    "layer1.1.bn2.bias",
    "layer2.0.downsample.0.weight",
    "layer2.0.downsample.1.running_var",
    "layer3.1.conv2.weight",
    "layer4.0.downsample.0.weight",
    "layer4.1.bn2.weight",
]


def test_trunk_uses_torchvision_names_and_shapes() -> None:
    state = ResNet18Trunk().state_dict()
    for key in TORCHVISION_KEYS:
        assert key in state
    assert state["conv1.weight"].shape == (64, 3, 7, 7)
    assert state["layer4.1.conv2.weight"].shape == (512, 512, 3, 3)
    # torchvision's resnet18 has 11,689,512 parameters; its fc layer 513,000 of them.
    assert sum(p.numel() for p in ResNet18Trunk().parameters()) == 11_689_512 - 513_000


def test_imagenet_weights_load_by_path(tmp_path) -> None:
    # A file laid out like resnet18-f37072fd.pth: trunk tensors plus the classifier.
    donor = ResNet18Trunk()
    with torch.no_grad():
        donor.conv1.weight.fill_(0.123)
    state = dict(donor.state_dict())
    state["fc.weight"] = torch.zeros(1000, 512)
    state["fc.bias"] = torch.zeros(1000)
    path = tmp_path / "resnet18-f37072fd.pth"
    torch.save(state, path)
    model = PerceptionModel(ModelConfig("separate", 64, 64))
    assert load_imagenet_trunk(model, path) == 2 * (len(state) - 2)
    assert torch.all(model.heading_net.trunk.conv1.weight == 0.123)
    assert torch.all(model.distance_net.trunk.conv1.weight == 0.123)
    torch.save({"something": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a torchvision ResNet-18"):
        load_imagenet_trunk(model, tmp_path / "bad.pth")


@pytest.mark.parametrize("variant", ["separate", "combined"])
@pytest.mark.parametrize("sigma", [False, True])
def test_outputs_in_physical_units(variant: str, sigma: bool) -> None:
    torch.manual_seed(0)
    model = PerceptionModel(ModelConfig(variant, 96, 72, sigma)).eval()
    out = model(torch.randn(3, 3, 72, 96))
    assert len(out) == (4 if sigma else 2)
    assert all(o.shape == (3,) for o in out)
    # Freshly initialised heads predict ≈ 0 normalised: heading ≈ 0°, d ≈ 0.5.
    assert torch.all(out[0].abs() < 3.0) and torch.all((out[1] - 0.5).abs() < 0.1)
    if sigma:
        assert torch.all(out[2] > 0) and torch.all(out[3] > 0)
    assert model.output_names()[:2] == ("heading_deg", "distance_ratio")


def test_default_input_is_320x240_and_bad_configs_are_refused() -> None:
    config = ModelConfig()
    assert (config.input_width, config.input_height, config.variant) == (320, 240, "separate")
    assert config.trunk_cells() == (10, 8)
    with pytest.raises(ValueError, match="variant"):
        ModelConfig("triple")
    with pytest.raises(ValueError, match="too small"):
        ModelConfig("combined", 8, 8)
