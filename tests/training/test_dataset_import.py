"""`cropfollow dataset import`: a farm's own annotated frames (any camera) become a dataset
whose labels are the annotated poses; bad lines are reported and skipped."""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import annotation_from_pose
from training.cli import _cmd_dataset_import
from training.data import read_labels, split_by_run
from training.dataset_import import DatasetImportError, import_dataset

# a farm's camera: not the default one (640x480, its own focal length)
CAMERA = Camera(fx=520.0, fy=520.0, cx=320.0, cy=240.0, width=640, height=480)
LANE_M = 0.76
TOL_DEG, TOL_RATIO = 0.05, 0.002  # the ground-truthing round trip (docs/ground-truthing.md)


def _frame(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(len(str(path))).integers(0, 255, (480, 640, 3), np.uint8)
    cv2.imwrite(str(path), img)


def _folder(tmp_path: Path) -> tuple[Path, list[tuple[float, float]]]:
    src = tmp_path / "farm"
    poses, lines = [], []
    for k, (yaw, ratio) in enumerate([(-6.0, 0.4), (3.0, 0.55), (8.0, 0.3), (0.5, 0.5)]):
        image = f"{'drive-a' if k < 2 else 'drive-b'}/f{k}.jpg"
        _frame(src / image)
        ann = annotation_from_pose(CAMERA, CameraPose(0.45, 2.0, 6.0, yaw), LANE_M, ratio)
        lines.append(json.dumps({**ann.to_dict(), "image": image}))
        poses.append((yaw, ratio))
    lines.append("{not json")
    escaping = json.loads(lines[0]) | {"image": "../outside.jpg"}
    _frame(tmp_path / "outside.jpg")
    lines.append(json.dumps(escaping))
    lines.append(json.dumps(json.loads(lines[0]) | {"image": "drive-a/missing.jpg"}))
    (src / "annotations.jsonl").write_text("\n".join(lines) + "\n")
    return src, poses


def test_annotated_frames_of_another_camera_import_as_their_poses(tmp_path: Path) -> None:
    src, poses = _folder(tmp_path)
    err = io.StringIO()
    r = import_dataset(src, tmp_path / "ds", CAMERA, err, crop="corn", growth_stage="late")
    assert (r.imported, r.refused, r.runs) == (4, 3, 2)
    report = err.getvalue()
    assert "annotations.jsonl:5: not valid JSON" in report
    assert ":6: no image ../outside.jpg" in report and ":7: no image drive-a/missing.jpg" in report
    rows = read_labels(tmp_path / "ds")
    for row, (yaw, ratio) in zip(rows, poses, strict=True):
        assert row.heading_deg == pytest.approx(yaw, abs=TOL_DEG)
        assert row.distance_ratio == pytest.approx(ratio, abs=TOL_RATIO)
        assert row.crop == "corn" and row.growth_stage == "late"
        assert cv2.imread(str(tmp_path / "ds" / row.image)) is not None
    assert [r.run for r in rows] == ["drive-a", "drive-a", "drive-b", "drive-b"]
    train, val = split_by_run(rows, seed=0)
    assert {r.run for r in train}.isdisjoint({r.run for r in val})
    # the annotations and camera travel with the frames: keypoint labels of this camera that
    # decode back to the labels
    from training.keypoint_data import read_keypoint_targets
    from training.keypoint_train import decode_all

    assert Camera.load(tmp_path / "ds" / "camera.json") == CAMERA
    targets = read_keypoint_targets(tmp_path / "ds", rows, 160, 120)
    assert targets.cameras[0] == CAMERA.resized(160, 120)
    heading, ratio, ok = decode_all(targets.points_px.astype(float), targets)
    assert ok.all()
    np.testing.assert_allclose(heading, [r.heading_deg for r in rows], atol=2e-3)
    np.testing.assert_allclose(ratio, [r.distance_ratio for r in rows], atol=2e-4)
    # with another camera (the default 320x240) the geometry refuses these frames: the
    # calibration given is the one used, and nothing is written
    err = io.StringIO()
    with pytest.raises(DatasetImportError, match="none of"):
        import_dataset(src, tmp_path / "ds2", Camera.default(), err)
    assert "annotations.jsonl:1:" in err.getvalue()
    assert not (tmp_path / "ds2" / "labels.csv").exists()


def test_refusals_keep_what_is_there(tmp_path: Path) -> None:
    src, _ = _folder(tmp_path)
    with pytest.raises(DatasetImportError, match=r"no annotations\.jsonl"):
        import_dataset(tmp_path / "empty", tmp_path / "x", CAMERA, io.StringIO())
    import_dataset(src, tmp_path / "ds", CAMERA, io.StringIO())
    before = (tmp_path / "ds" / "labels.csv").read_bytes()
    with pytest.raises(DatasetImportError, match="already holds a dataset"):
        import_dataset(src, tmp_path / "ds", CAMERA, io.StringIO())
    assert (tmp_path / "ds" / "labels.csv").read_bytes() == before
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps(CAMERA.to_dict()))
    args = argparse.Namespace(
        folder=src, camera=camera, out=tmp_path / "cmd", run="one", crop="", growth_stage=""
    )
    assert _cmd_dataset_import(args) == 1  # imported, with refused lines: says so
    assert {r.run for r in read_labels(tmp_path / "cmd")} == {"one"}


def test_frames_of_a_lens_import_with_pinhole_annotations(tmp_path: Path) -> None:
    lens = Camera(fx=520.0, fy=520.0, cx=320.0, cy=240.0, width=640, height=480, k1=-0.2, k2=0.05)
    src = tmp_path / "farm"
    pinhole = annotation_from_pose(lens, CameraPose(0.45, 2.0, 6.0, 5.0), LANE_M, 0.4)
    body = {**pinhole.to_dict(), "image": "drive/f0.jpg"}
    for key in ("left_row", "right_row", "horizon"):  # drawn on the recorded frame
        body[key] = [list(p) for p in lens.distort_px(body[key])]
    body["stalks"] = []
    _frame(src / "drive/f0.jpg")
    (src / "annotations.jsonl").write_text(json.dumps(body) + "\n")
    import_dataset(src, tmp_path / "ds", lens, io.StringIO())
    (row,) = read_labels(tmp_path / "ds")
    assert row.heading_deg == pytest.approx(5.0, abs=TOL_DEG)
    assert row.distance_ratio == pytest.approx(0.4, abs=TOL_RATIO)
    kept = json.loads((tmp_path / "ds" / "annotations.jsonl").read_text())
    np.testing.assert_allclose(kept["left_row"], pinhole.left_row, atol=1e-3)
    assert Camera.load(tmp_path / "ds" / "camera.json") == lens
