"""The keypoint family: model, labels, training, export, package, robot runtime, evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cropfollow.camera import Camera
from cropfollow.keypoints import (
    KEYPOINT_OUTPUTS,
    KEYPOINT_SIGMA_OUTPUTS,
    CameraGeometry,
    decode,
)
from cropfollow.modelpack import PackageError, load_public_key, open_package, write_keypair
from cropfollow.preprocess import InputSpec, resize_rgb
from robot_agent.perception import Perception
from training.data import load_frames, read_labels
from training.evaluate import evaluate
from training.keypoint_data import read_keypoint_targets
from training.keypoint_export import export_keypoints
from training.keypoint_model import KeypointConfig, KeypointModel, load_trunk_from_regression
from training.keypoint_train import KeypointTrainConfig, train_keypoints
from training.packaging import pack_export

TINY_KP = KeypointConfig(32, 24)


@pytest.fixture(scope="module")
def kp_run(tiny_data, tiny_run, tmp_path_factory) -> Path:
    """Four epochs from the tiny regression run's trunk."""
    out = tmp_path_factory.mktemp("kp") / "run"
    train_keypoints(
        KeypointTrainConfig(
            str(tiny_data),
            str(out),
            TINY_KP,
            epochs=4,
            batch_size=16,
            lr=1e-3,
            init_checkpoint=str(tiny_run / "best.pt"),
            precision="fp32",
        )
    )
    return out


def test_keypoint_labels_decode_to_the_dataset_labels(tiny_data) -> None:
    rows = read_labels(tiny_data)
    t = read_keypoint_targets(tiny_data, rows, 32, 24)
    assert t.valid.mean() > 0.95
    for i, r in enumerate(rows):
        if not t.valid[i].all():
            continue
        got = decode(t.points_px[i].astype(float), t.cameras[i], t.down[i])
        assert got.heading_deg == pytest.approx(r.heading_deg, abs=2e-3)  # labels: 4 decimals
        assert got.distance_ratio == pytest.approx(r.distance_ratio, abs=2e-4)


def test_soft_argmax_decodes_a_peaked_heatmap_to_its_bin() -> None:
    model = KeypointModel(TINY_KP)
    xl = torch.full((1, 3, model.nx), -50.0)
    yl = torch.full((1, 3, model.ny), -50.0)
    for k, (ix, iy) in enumerate([(70, 30), (10, 60), (150, 60)]):
        xl[0, k, ix] = 10.0
        yl[0, k, iy] = 10.0
    mean, sigma = model.decode_logits(xl, yl)
    want = [
        model.x_bins[70],
        model.y_bins[30],
        model.x_bins[10],
        model.y_bins[60],
        model.x_bins[150],
        model.y_bins[60],
    ]
    np.testing.assert_allclose(mean[0].numpy(), torch.stack(want).numpy(), atol=1e-3)
    assert float(sigma.max()) < 0.2
    outs = model(torch.zeros(2, 3, 24, 32))
    assert len(outs) == len(model.output_names()) == 12
    assert all(o.shape == (2,) for o in outs)


def test_the_trunk_and_head_start_from_a_regression_checkpoint(tiny_run) -> None:
    state = torch.load(tiny_run / "best.pt", map_location="cpu", weights_only=False)["model"]
    model = KeypointModel(TINY_KP)
    assert load_trunk_from_regression(model, state) > 100
    assert torch.equal(model.net.trunk.conv1.weight, state["net.trunk.conv1.weight"])
    assert torch.equal(model.net.head_fc[1].weight, state["net.head_fc.1.weight"])
    with pytest.raises(ValueError, match="combined"):
        load_trunk_from_regression(model, {"heading_net.trunk.conv1.weight": torch.zeros(1)})


def test_training_lowers_the_loss_and_validates_on_decoded_labels(kp_run) -> None:
    history = [json.loads(x) for x in (kp_run / "history.jsonl").read_text().splitlines()]
    assert len(history) == 4
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    last = history[-1]
    assert {"val_heading_l1_deg", "val_distance_l1", "val_keypoint_l1_px"} <= set(last)
    assert json.loads((kp_run / "config.json").read_text())["family"] == "keypoints"
    with pytest.raises(FileExistsError, match="--resume"):
        train_keypoints(KeypointTrainConfig("unused", str(kp_run), TINY_KP))


@pytest.fixture(scope="module")
def kp_package(kp_run, tiny_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("kpexport")
    result = export_keypoints(kp_run / "best.pt", tiny_data, out, frames=24, int8_required=False)
    keys = tmp_path_factory.mktemp("kpkeys")
    private, public = write_keypair(keys)
    data = pack_export(out, private, name="kp", version="kp-test", precision="fp32")
    path = keys / "kp.cfpkg"
    path.write_bytes(data)
    return path, public, result


def test_export_checks_itself_and_the_manifest_names_the_family(kp_package) -> None:
    path, public, result = kp_package
    report = result.report
    assert report["family"] == "keypoints"
    assert max(report["torch_vs_onnxruntime_max_abs"].values()) < 1e-3
    assert set(report["int8_vs_fp32_mean_l1"]) == {"heading_deg", "distance_ratio", "keypoints_px"}
    assert len(report["sigma_scale"]) == 6 and all(v > 0 for v in report["sigma_scale"].values())
    package = open_package(path, [load_public_key(public)])
    assert package.manifest.family == "keypoints"
    names = {o.name for o in package.manifest.outputs}
    assert names == set(KEYPOINT_OUTPUTS + KEYPOINT_SIGMA_OUTPUTS)
    assert package.manifest.test_vectors is not None
    assert package.manifest.test_vectors.tolerance["vp_x_px"] == 0.1


def test_the_robot_needs_its_geometry_and_decodes_as_evaluation_does(kp_package, tiny_data) -> None:
    path, public, _ = kp_package
    package = open_package(path, [load_public_key(public)])
    with pytest.raises(PackageError, match="mount_pitch_deg"):
        Perception(package, threads=1)
    geometry = CameraGeometry(Camera.default(), 0.0, 10.0)
    perception = Perception(package, threads=1, geometry=geometry)
    rows = read_labels(tiny_data)[:6]
    frames = load_frames(tiny_data, rows, InputSpec(32, 24))
    import cv2

    for r, rgb in zip(rows, frames.images, strict=True):
        bgr = cv2.imread(str(tiny_data / r.image))
        got = perception.predict_image(bgr, 1.0)
        assert np.isfinite([got.heading_deg, got.distance_ratio]).all()
        assert got.sigma_heading_deg is not None and got.sigma_heading_deg > 0
        # the same network outputs decoded by the shared geometry
        from training.export import run_onnx, session

        x = (
            (
                (resize_rgb(bgr, 32, 24) / 255.0 - np.array(InputSpec(32, 24).mean_rgb))
                / np.array(InputSpec(32, 24).std_rgb)
            )
            .astype(np.float32)
            .transpose(2, 0, 1)[None]
        )
        out = run_onnx(session(package.network_bytes(), threads=1), x)
        want = geometry.decode(
            [float(out[n][0]) for n in KEYPOINT_OUTPUTS],
            [float(out[n][0]) for n in KEYPOINT_SIGMA_OUTPUTS],
            32,
            24,
        )
        assert got.heading_deg == pytest.approx(want.heading_deg, abs=1e-4)
        assert got.distance_ratio == pytest.approx(want.distance_ratio, abs=1e-5)
        assert rgb.shape == (24, 32, 3)
    # a frame the agent stamped with the IMU's tilt decodes with the tilt on top of the mount
    from robot_agent.hardware import CameraFrame

    points = [float(out[n][0]) for n in KEYPOINT_OUTPUTS]
    sigmas = [float(out[n][0]) for n in KEYPOINT_SIGMA_OUTPUTS]
    tilted = perception.predict(CameraFrame(bgr, 1.0, 0, tilt_deg=(1.5, 4.0)))
    want = geometry.decode(points, sigmas, 32, 24, (1.5, 4.0))
    assert tilted.heading_deg == pytest.approx(want.heading_deg, abs=1e-4)
    assert tilted.distance_ratio == pytest.approx(want.distance_ratio, abs=1e-5)
    level = perception.predict(CameraFrame(bgr, 1.0, 0))
    assert level.distance_ratio == pytest.approx(got.distance_ratio, abs=1e-6)


def test_evaluate_reports_a_keypoint_model_on_the_same_tables(kp_run, tiny_data, tmp_path) -> None:
    m = evaluate(kp_run / "best.pt", tiny_data, tmp_path / "report", split="all")
    assert m["family"] == "keypoints"
    assert m["frames"] == len(read_labels(tiny_data))
    assert "not_decoded" in m and 0 <= m["not_decoded"] <= m["frames"]
    assert m["model_l1"]["heading_deg"]["mean"] > 0
    assert "sigma_calibration" in m
    assert "Family: keypoints" in (tmp_path / "report" / "report.md").read_text()


def test_a_regression_package_manifest_has_no_family_key(tiny_run, tiny_data, tmp_path) -> None:
    from training.export import export

    export(tiny_run / "best.pt", tiny_data, tmp_path / "e", frames=16, int8_required=False)
    private, public = write_keypair(tmp_path)
    data = pack_export(tmp_path / "e", private, name="r", version="r-1", precision="fp32")
    import io
    import zipfile

    manifest = json.loads(zipfile.ZipFile(io.BytesIO(data)).read("manifest.json"))
    assert "family" not in manifest
    (tmp_path / "r.cfpkg").write_bytes(data)
    assert open_package(tmp_path / "r.cfpkg", [load_public_key(public)]).manifest.family == (
        "regression"
    )


def test_model_verify_and_info_accept_a_keypoint_package(kp_package, capsys) -> None:
    import argparse

    from robot_agent.cli import _cmd_model_info, _cmd_model_verify

    path, public, _ = kp_package
    args = argparse.Namespace(package=path, key=[public], json=False)
    assert _cmd_model_verify(args) == 0
    assert "(keypoints, combined, fp32)" in capsys.readouterr().out
    assert _cmd_model_info(args) == 0
    assert "vp_x_px [px]" in capsys.readouterr().out
