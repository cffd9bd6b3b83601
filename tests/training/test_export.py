"""Export: torch ↔ onnxruntime round trip, INT8, packing, and the robot runtime on the result."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cropfollow.modelpack import (
    PackageError,
    load_private_key,
    load_public_key,
    open_package,
    pack,
    write_keypair,
)
from cropfollow.preprocess import InputSpec, prepare, resize_rgb
from robot_agent.hardware import CameraFrame
from robot_agent.perception import Perception
from training.data import to_input
from training.export import export
from training.packaging import manifest_fields, pack_export


@pytest.fixture(scope="module")
def exported(tiny_run, tiny_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    result = export(tiny_run / "best.pt", tiny_data, out, frames=24)
    return out, result


@pytest.fixture(scope="module")
def signing(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    private, public = write_keypair(d)
    return private, public


def test_export_round_trip_and_int8(exported) -> None:
    out, _ = exported
    report = json.loads((out / "export.json").read_text())
    assert max(report["torch_vs_onnxruntime_max_abs"].values()) < 1e-3
    assert report["int8_within_target"]
    assert report["int8_bytes"] < 0.4 * report["fp32_bytes"]
    import onnx

    model = onnx.load(str(out / "model.int8.onnx"))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops  # QDQ format
    # the image's convolution and the head's take float weights; every other one int8
    dequantised = {o for n in model.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    int8_convs = {
        n.name for n in model.graph.node if n.op_type == "Conv" and n.input[1] in dequantised
    }
    convs = {n.name for n in model.graph.node if n.op_type == "Conv"}
    assert convs - int8_convs == {"/net/trunk/conv1/Conv", "/net/head_conv/head_conv.0/Conv"}
    assert len(int8_convs) == len(convs) - 2 > 10


def test_package_runs_on_the_robot_runtime(exported, signing, tmp_path) -> None:
    out, _ = exported
    private, public = signing
    path = tmp_path / "m.cfpkg"
    path.write_bytes(pack_export(out, private, name="t", version="0.1"))
    perception = Perception.from_file(path, [public], threads=1)
    # the package carries test vectors from the training data's validation frames, and the
    # robot's self-test reproduces them with the network it runs
    from robot_agent.updater.selftest import run_self_test

    vectors = perception.package.manifest.test_vectors
    assert vectors is not None and 1 <= len(vectors.vectors) <= 4
    assert vectors.tolerance == {
        "heading_deg": 0.1,
        "distance_ratio": 0.005,
        "heading_sigma_deg": 0.1,
        "distance_ratio_sigma": 0.005,
    }
    # the frames with the extreme outputs, each once
    assert len({v.frame_sha256 for v in vectors.vectors}) == len(vectors.vectors)
    assert "test vectors reproduce" in run_self_test(perception.package, perception.session)
    frame = CameraFrame(
        np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8), 12.5, 3
    )
    result = perception.predict(frame)
    assert result.stamp_s == 12.5 and result.model_version == "0.1"
    assert (
        np.isfinite(result.heading_deg)
        and result.sigma_heading_deg is not None
        and result.sigma_heading_deg > 0
    )


def test_network_that_does_not_take_the_declared_input_is_refused(exported, signing) -> None:
    out, _ = exported
    private, public = signing
    report = json.loads((out / "export.json").read_text())
    report["input"] = {**report["input"], "width": 320, "height": 240}  # the network takes 32x24
    fields = manifest_fields(
        report, name="t", version="bad", precision="int8", network="model.int8.onnx", metrics={}
    )
    data = pack(
        fields,
        {"model.int8.onnx": (out / "model.int8.onnx").read_bytes()},
        load_private_key(private),
    )
    package = open_package(data, [load_public_key(public)])
    with pytest.raises(PackageError, match="takes input of shape"):
        Perception(package, threads=1)
    fields = manifest_fields(
        report, name="t", version="bad", precision="int8", network="model.int8.onnx", metrics={}
    )
    data = pack(fields, {"model.int8.onnx": b"not an onnx graph"}, load_private_key(private))
    with pytest.raises(PackageError, match="does not load"):
        Perception(open_package(data, [load_public_key(public)]), threads=1)


def test_preprocessing_parity_between_training_and_robot() -> None:
    spec = InputSpec(160, 120)
    frame = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    robot = prepare(frame, spec)
    training = to_input(torch.from_numpy(resize_rgb(frame, 160, 120)[None]), spec).numpy()
    np.testing.assert_allclose(robot, training, atol=1e-6)
    # The block average is what it says: one output pixel is the mean of a 2x2 block (BGR → RGB).
    assert (
        resize_rgb(frame, 160, 120)[0, 0, 0] == (int(frame[:2, :2, 2].astype(int).sum()) + 2) // 4
    )


def test_sigma_calibration_is_baked_into_the_exported_network(exported, tiny_data) -> None:
    """The exported σ covers 68% of the check frames' errors, whatever the trained σ was."""
    out, result = exported
    scale = result.report["sigma_scale"]
    assert scale["heading"] > 0 and scale["distance_ratio"] > 0
    from training.data import load_frames, read_labels
    from training.export import run_onnx, session

    spec = InputSpec.from_dict(result.report["input"])
    rows = read_labels(tiny_data)
    frames = load_frames(tiny_data, rows, spec)
    x = to_input(torch.from_numpy(frames.images), spec).numpy()
    y = run_onnx(session(out / "model.fp32.onnx"), x)
    cover = np.mean(np.abs(y["heading_deg"] - frames.heading_deg) <= y["heading_sigma_deg"])
    assert 0.35 < cover < 0.95  # calibrated on a subset: near 68%, far from the raw σ's


def test_pack_needs_frames_for_the_test_vectors(exported, signing, tmp_path) -> None:
    out, _ = exported
    private, _ = signing
    with pytest.raises(PackageError, match="pass --data DIR"):
        pack_export(out, private, name="t", version="0.1", data=tmp_path / "nowhere")


def test_model_pack_command_takes_the_vectors_frames_from_data(
    exported, signing, tiny_data, tmp_path, capsys
) -> None:
    from cropfollow_tools.cli import main

    out, _ = exported
    private, public = signing
    target = tmp_path / "m.cfpkg"
    args = ["model", "pack", "--export", str(out), "--key", str(private), "--version", "0.2"]
    assert main([*args, "--data", str(tiny_data), "--out", str(target)]) == 0
    assert f"wrote {target}" in capsys.readouterr().out
    package = open_package(target.read_bytes(), [load_public_key(public)])
    assert package.manifest.test_vectors is not None
    assert "one_row" not in package.manifest.training
    assert Perception(package, threads=1).one_row is False


def test_pack_one_row_declares_it_and_the_robots_results_carry_it(
    exported, signing, tiny_data, tmp_path
) -> None:
    """`model pack --one-row` writes training "one_row" into the manifest; the robot's
    perception then marks each result as trusted from one row (the agent follows one row)."""
    from cropfollow_tools.cli import main

    out, _ = exported
    private, public = signing
    target = tmp_path / "m.cfpkg"
    args = ["model", "pack", "--export", str(out), "--key", str(private), "--version", "0.3"]
    assert main([*args, "--data", str(tiny_data), "--one-row", "--out", str(target)]) == 0
    perception = Perception.from_file(target, [public], threads=1)
    assert perception.package.manifest.training["one_row"] is True
    # the rest of the training record is the export's
    assert perception.package.manifest.training["data"]
    frame = CameraFrame(np.zeros((240, 320, 3), np.uint8), 1.0, 1)
    assert perception.predict(frame).one_row is True
    assert perception.predict(frame).observation().one_row is True


def test_add_one_row_puts_an_exports_network_beside_a_packages_own(
    exported, signing, tiny_data, tmp_path, capsys
) -> None:
    """`model add-one-row PACKAGE --export DIR`: a new version with PACKAGE's network, vectors
    and training record untouched and the export's network as its one-row network, with its
    own test vectors; the robot's perception loads both and the self-test runs both."""
    from cropfollow_tools.cli import main
    from robot_agent.updater.selftest import run_self_test

    out, _ = exported
    private, public = signing
    base = tmp_path / "base.cfpkg"
    pack_args = ["model", "pack", "--export", str(out), "--key", str(private), "--version", "0.4"]
    assert main([*pack_args, "--data", str(tiny_data), "--out", str(base)]) == 0
    target = tmp_path / "two.cfpkg"
    args = ["model", "add-one-row", str(base), "--trusted-key", str(public), "--export", str(out)]
    args += ["--key", str(private), "--data", str(tiny_data)]
    assert main([*args, "--version", "0.4", "--out", str(target)]) == 2
    assert "is PACKAGE's own" in capsys.readouterr().err and not target.exists()
    assert main([*args, "--version", "0.5", "--out", str(target)]) == 0
    assert "as its one-row network" in capsys.readouterr().out
    before = open_package(base.read_bytes(), [load_public_key(public)])
    after = open_package(target.read_bytes(), [load_public_key(public)])
    m = after.manifest
    assert m.version == "0.5" and m.one_row_network == "one_row.int8.onnx"
    assert after.network_bytes() == before.network_bytes()
    assert after.one_row_network_bytes() == (out / "model.int8.onnx").read_bytes()
    assert m.test_vectors == before.manifest.test_vectors and m.one_row_test_vectors is not None
    assert (
        m.training["base_version"] == "0.4"
        and m.training["data"] == before.manifest.training["data"]
    )
    assert m.training["one_row_network"]["precision"] == "int8"
    perception = Perception(after, threads=1)
    assert perception.one_row_session is not None and perception.one_row is False
    assert "one-row test vectors reproduce" in run_self_test(
        after, perception.session, perception.one_row_session
    )
    # a fine-tuned main network packed with --one-row-from keeps the one-row network
    kept = tmp_path / "kept.cfpkg"
    carry = [*pack_args[:-1], "0.8", "--data", str(tiny_data), "--one-row-from", str(target)]
    assert main([*carry, "--out", str(kept)]) == 2
    assert "needs --one-row-key" in capsys.readouterr().err and not kept.exists()
    assert main([*carry, "--one-row-key", str(public), "--out", str(kept)]) == 0
    carried = open_package(kept.read_bytes(), [load_public_key(public)])
    assert carried.one_row_network_bytes() == after.one_row_network_bytes()
    assert carried.manifest.one_row_test_vectors == m.one_row_test_vectors
    assert carried.manifest.training["one_row_network"]["carried_from"] == "0.5"
    assert (
        main(
            [
                *pack_args[:-1],
                "0.9",
                "--data",
                str(tiny_data),
                "--one-row-from",
                str(base),
                "--one-row-key",
                str(public),
                "--out",
                str(kept),
            ]
        )
        == 2
    )
    assert "0.4 has no one-row network to carry" in capsys.readouterr().err
    # a package from before test vectors (the shipped sim-0.2) gets them for its network too
    from cropfollow.modelpack import Package
    from training.packaging import add_one_row_network

    old = Package(before.manifest.model_copy(update={"test_vectors": None}), before.files)
    made = add_one_row_network(old, out, private, version="0.5b", data=tiny_data)
    renewed = open_package(made, [load_public_key(public)]).manifest
    assert renewed.test_vectors is not None and renewed.one_row_test_vectors is not None
    # a package that has one already, and an export fed another way, are refused
    again = [*args, "--version", "0.6", "--out", str(tmp_path / "three.cfpkg")]
    assert main([again[0], again[1], str(target), *again[3:]]) == 2
    assert "already has a one-row network" in capsys.readouterr().err
    other = tmp_path / "other-export"
    other.mkdir()
    report = json.loads((out / "export.json").read_text())
    report["input"] = {**report["input"], "width": report["input"]["width"] * 2}
    (other / "export.json").write_text(json.dumps(report))
    (other / "model.int8.onnx").write_bytes((out / "model.int8.onnx").read_bytes())
    wrong = [*args, "--version", "0.7", "--out", str(tmp_path / "four.cfpkg")]
    wrong[wrong.index(str(out))] = str(other)
    assert main(wrong) == 2
    assert "the export's input is not the package's" in capsys.readouterr().err


def test_an_int8_miss_is_an_error_unless_optional_and_auto_packs_fp32(
    tiny_run, tiny_data, signing, tmp_path, monkeypatch, capsys
) -> None:
    import argparse

    import training.export as export_module
    from training.cli import _cmd_model_pack

    monkeypatch.setattr(export_module, "INT8_HEADING_TOL_DEG", 0.0)  # nothing meets it
    with pytest.raises(export_module.ExportError, match="INT8 differs"):
        export(tiny_run / "best.pt", tiny_data, tmp_path / "strict", frames=24)
    r = export(tiny_run / "best.pt", tiny_data, tmp_path / "e", frames=24, int8_required=False)
    assert r.report["int8_within_target"] is False
    private, public = signing
    args = argparse.Namespace(
        export=tmp_path / "e",
        key=private,
        name="t",
        version="0.2",
        precision="auto",
        metrics=None,
        data=None,
        one_row=False,
        one_row_from=None,
        one_row_key=None,
        out=tmp_path / "t.cfpkg",
    )
    assert _cmd_model_pack(args) == 0
    assert "precision auto: fp32" in capsys.readouterr().err
    package = open_package(args.out.read_bytes(), [load_public_key(public)])
    assert package.manifest.precision == "fp32" and package.manifest.network == "model.fp32.onnx"
    # an export within target packs INT8 under auto
    monkeypatch.setattr(export_module, "INT8_HEADING_TOL_DEG", 0.1)
    export(tiny_run / "best.pt", tiny_data, tmp_path / "ok", frames=24)
    args.export, args.out = tmp_path / "ok", tmp_path / "ok.cfpkg"
    assert _cmd_model_pack(args) == 0
    assert (
        open_package(args.out.read_bytes(), [load_public_key(public)]).manifest.precision == "int8"
    )
