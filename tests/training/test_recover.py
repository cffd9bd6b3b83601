"""Recovering a checkpoint from a package: the network the package runs, batch norms that
change nothing on the data, a checkpoint that training and export take."""

from __future__ import annotations

import copy

import numpy as np
import onnx
import pytest
import torch
from torch import nn

from cropfollow.modelpack import load_private_key, load_public_key, open_package, pack
from cropfollow.preprocess import InputSpec
from tests.training.conftest import TINY
from training.cli import _cmd_model_recover
from training.data import load_frames, read_labels, split_by_run, to_input
from training.export import export, run_onnx, session
from training.packaging import manifest_fields, pack_export
from training.recover import RecoveryError, _module_name, recover
from training.train import load_checkpoint


@pytest.fixture(scope="module")
def exported(tiny_run, tiny_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    export(tiny_run / "best.pt", tiny_data, out, frames=24)
    return out


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    from cropfollow.modelpack import write_keypair

    return write_keypair(tmp_path_factory.mktemp("keys"))


def _package(exported, keys, precision: str = "int8"):
    private, public = keys
    data = pack_export(exported, private, name="t", version="0.1", precision=precision)
    return open_package(data, [load_public_key(public)])


def _frames(tiny_data) -> torch.Tensor:
    spec = InputSpec(TINY.input_width, TINY.input_height)
    return to_input(
        torch.from_numpy(load_frames(tiny_data, read_labels(tiny_data), spec).images), spec
    )


def test_module_names_follow_torch_scopes() -> None:
    assert _module_name("/net/trunk/layer4/layer4.1/conv1/Conv") == "net.trunk.layer4.1.conv1"
    assert (
        _module_name("/net/trunk/layer2/layer2.0/downsample/downsample.0/Conv")
        == "net.trunk.layer2.0.downsample.0"
    )
    assert _module_name("/net/head_fc/head_fc.1/Gemm") == "net.head_fc.1"
    assert _module_name("/net/trunk/conv1/Conv") == "net.trunk.conv1"


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_the_recovered_network_gives_the_packages_outputs(
    exported, keys, tiny_data, precision
) -> None:
    package = _package(exported, keys, precision)
    r = recover(package, tiny_data)
    x = _frames(tiny_data)
    theirs = run_onnx(session(package.network_bytes()), x.numpy())
    with torch.no_grad():
        ours = dict(zip(r.model.output_names(), (t.numpy() for t in r.model(x)), strict=True))
    # float weights: the same network to float rounding; int8: within the activations' step
    tol = {"fp32": 1e-3, "int8": 0.3}[precision]
    for name in ("heading_deg", "distance_ratio", "heading_sigma_deg", "distance_ratio_sigma"):
        scale = 1.0 if name.startswith("heading") else 0.05
        assert np.mean(np.abs(ours[name] - theirs[name])) < tol * scale, name
    assert r.heading_l1_deg < tol and r.frames == len(x)
    # the σ calibration came back (the export baked a scale ≠ 1 into the graph)
    assert not torch.allclose(r.model.sigma_scale, torch.ones(2))


def test_batch_norms_on_batch_statistics_change_nothing_on_the_frames_they_came_from(
    exported, keys, tiny_data
) -> None:
    """The point of the unfolding: training mode (batch statistics) starts where the package
    is, instead of batch norms that first undo what the network learned."""
    r = recover(_package(exported, keys, "fp32"), tiny_data)  # 72 frames: all of them
    x = _frames(tiny_data)
    r.model.eval()
    with torch.no_grad():
        evaluated = r.model(x)[0]
        for m in r.model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.train()
        batch_mode = r.model(x)[0]
    assert torch.max(torch.abs(evaluated - batch_mode)) < 1e-2  # degrees
    # a plain reload (unit batch norms behind folded convolutions) is far off in train mode
    naive = copy.deepcopy(r.model)
    for m in naive.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.zero_(), m.running_var.fill_(1.0), m.weight.data.fill_(1.0)
            m.train()
    with torch.no_grad():
        assert torch.mean(torch.abs(naive(x)[0] - evaluated)) > 0.1  # 10x the bound above


def test_the_checkpoint_trains_on_and_validates_as_the_package_does(
    exported, keys, tiny_data, tiny_run, tmp_path
) -> None:
    package = _package(exported, keys)
    path = tmp_path / "recovered.pt"
    torch.save(recover(package, tiny_data).checkpoint(package), path)
    model, config, state = load_checkpoint(path)
    assert config.model == TINY and state["recovered_from"]["version"] == "0.1"
    # on the validation frames the recovered model scores as the trained run did
    original, _, _ = load_checkpoint(tiny_run / "best.pt")
    _, val = split_by_run(read_labels(tiny_data), config.seed)
    spec = InputSpec(TINY.input_width, TINY.input_height)
    frames = load_frames(tiny_data, val, spec)
    x = to_input(torch.from_numpy(frames.images), spec)
    with torch.no_grad():
        err_recovered = np.mean(np.abs(model(x)[0].numpy() - frames.heading_deg))
        err_original = np.mean(np.abs(original(x)[0].numpy() - frames.heading_deg))
    assert abs(err_recovered - err_original) < 0.3
    from training.train import TrainConfig, train

    metrics = train(
        TrainConfig(
            str(tiny_data),
            str(tmp_path / "ft"),
            TINY,
            epochs=1,
            batch_size=16,
            lr=1e-5,
            precision="fp32",
            init_checkpoint=str(path),
        )
    )
    # a small step from where it was, not a restart from scratch
    assert abs(metrics["val_heading_l1_deg"] - err_original) < 1.0


def test_a_graph_that_is_not_a_cropfollow_network_is_refused(exported, keys, tiny_data) -> None:
    private, public = keys
    graph = onnx.load(str(exported / "model.int8.onnx"))
    conv = next(n for n in graph.graph.node if n.op_type == "Conv")
    conv.name = "/backbone/stem/Conv"
    import json

    report = json.loads((exported / "export.json").read_text())
    fields = manifest_fields(
        report, name="t", version="x", precision="int8", network="model.int8.onnx", metrics={}
    )
    data = pack(fields, {"model.int8.onnx": graph.SerializeToString()}, load_private_key(private))
    with pytest.raises(RecoveryError, match="not a CropFollow perception network"):
        recover(open_package(data, [load_public_key(public)]), tiny_data)


def test_the_command_writes_a_checkpoint_and_refuses_an_untrusted_package(
    exported, keys, tiny_data, tmp_path, capsys
) -> None:
    import argparse

    private, public = keys
    pkg = tmp_path / "t.cfpkg"
    pkg.write_bytes(pack_export(exported, private, name="t", version="0.1"))
    out = tmp_path / "t.pt"
    args = argparse.Namespace(package=pkg, key=[public], data=tiny_data, out=out)
    assert _cmd_model_recover(args) == 0
    assert "within" in capsys.readouterr().out and load_checkpoint(out)[1].model == TINY
    from cropfollow.modelpack import write_keypair

    _, stranger = write_keypair(tmp_path / "other")
    out.unlink()
    args = argparse.Namespace(package=pkg, key=[stranger], data=tiny_data, out=out)
    assert _cmd_model_recover(args) == 2
    assert "recover:" in capsys.readouterr().err and not out.exists()


def test_a_fine_tune_with_frozen_batch_norms_keeps_their_statistics(
    tiny_data, tiny_run, tmp_path
) -> None:
    from training.train import TrainConfig, train

    donor, _, _ = load_checkpoint(tiny_run / "best.pt")
    before = {n: b.clone() for n, b in donor.state_dict().items() if "running_" in n}
    for freeze in (True, False):
        out = tmp_path / f"ft-{freeze}"
        train(
            TrainConfig(
                str(tiny_data),
                str(out),
                TINY,
                epochs=1,
                batch_size=16,
                lr=1e-4,
                precision="fp32",
                init_checkpoint=str(tiny_run / "best.pt"),
                freeze_batch_norm=freeze,
            )
        )
        model, config, _ = load_checkpoint(out / "checkpoint.pt")
        after = model.state_dict()
        same = all(torch.equal(after[n], b) for n, b in before.items())
        assert same is freeze, f"freeze_batch_norm={freeze}"
        assert config.freeze_batch_norm is freeze
        # the weights trained either way
        assert not torch.equal(
            after["net.predict.weight"], donor.state_dict()["net.predict.weight"]
        )
