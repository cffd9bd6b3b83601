"""The domain's commands: label, gt, camera (the whole command's checks are in
tests/cropfollow_tools/test_cli.py)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from cropfollow.drawing import read_png
from cropfollow_tools.cli import main


def _camera_file(tmp_path: Path) -> Path:
    path = tmp_path / "camera.json"
    assert main(["camera", "default", "--out", str(path)]) == 0
    return path


def test_label_writes_good_lines_and_reports_bad_ones(tmp_path, capsys) -> None:
    camera = _camera_file(tmp_path)
    synth = tmp_path / "synth.jsonl"
    truth = tmp_path / "truth.csv"
    assert (
        main(
            [
                "gt",
                "synth",
                "--count",
                "4",
                "--noise-px",
                "0",
                "--out",
                str(synth),
                "--truth",
                str(truth),
            ]
        )
        == 0
    )
    lines = synth.read_text().splitlines()
    broken = json.loads(lines[1])
    del broken["right_row"]
    annotations = tmp_path / "ann.jsonl"
    annotations.write_text(
        "\n".join([lines[0], json.dumps(broken), "{not json", "", lines[2], lines[3]]) + "\n"
    )
    out = tmp_path / "labels.csv"
    capsys.readouterr()
    rc = main(["label", str(annotations), "--camera", str(camera), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"{annotations}:2: missing key(s) 'right_row'" in err
    assert f"{annotations}:3: not valid JSON" in err
    assert "labelled 3 of 5" in err
    rows = list(csv.DictReader(out.open()))
    assert [r["image"] for r in rows] == [json.loads(lines[i])["image"] for i in (0, 2, 3)]
    assert list(rows[0]) == ["image", "heading_deg", "distance_ratio", "roll_deg", "pitch_deg"]
    true = {r["image"]: r for r in csv.DictReader(truth.open())}
    for r in rows:
        assert float(r["heading_deg"]) == pytest.approx(
            float(true[r["image"]]["heading_deg"]), abs=0.01
        )
        assert float(r["distance_ratio"]) == pytest.approx(
            float(true[r["image"]]["distance_ratio"]), abs=1e-3
        )
    assert not (tmp_path / "labels.csv.partial").exists()


def test_label_exit_status_is_zero_when_all_lines_are_good(tmp_path, capsys) -> None:
    camera = _camera_file(tmp_path)
    synth = tmp_path / "synth.jsonl"
    main(["gt", "synth", "--count", "3", "--out", str(synth)])
    capsys.readouterr()
    assert main(["label", str(synth), "--camera", str(camera)]) == 0
    stdout = capsys.readouterr().out
    assert stdout.startswith("image,heading_deg,distance_ratio,roll_deg,pitch_deg\n")
    assert len(stdout.splitlines()) == 4


def test_label_with_missing_files_says_so(tmp_path, capsys) -> None:
    camera = _camera_file(tmp_path)
    assert main(["label", str(tmp_path / "none.jsonl"), "--camera", str(camera)]) == 2
    assert "No such file" in capsys.readouterr().err
    synth = tmp_path / "s.jsonl"
    synth.write_text("")
    assert main(["label", str(synth), "--camera", str(tmp_path / "nocam.json")]) == 2
    assert "cannot read camera file" in capsys.readouterr().err


def test_label_keeps_an_existing_output_when_input_is_missing(tmp_path) -> None:
    camera = _camera_file(tmp_path)
    out = tmp_path / "labels.csv"
    out.write_text("precious\n")
    assert (
        main(["label", str(tmp_path / "none.jsonl"), "--camera", str(camera), "--out", str(out)])
        == 2
    )
    assert out.read_text() == "precious\n"


def test_gt_check_prints_both_modes(capsys) -> None:
    assert main(["gt", "check", "--count", "20"]) == 0
    out = capsys.readouterr().out
    assert "horizon" in out and "stalks" in out and "median / p95 / max" in out


def test_gt_figure_writes_four_panels(tmp_path) -> None:
    out = tmp_path / "fig.png"
    assert main(["gt", "figure", "--out", str(out)]) == 0
    image = read_png(out)
    assert image.shape[0] > 480 and image.shape[1] > 4 * 640
    # Each colour of the legend is drawn.
    for colour in ((250, 210, 40), (235, 60, 50), (60, 120, 240)):
        assert (image == colour).all(axis=2).any()


def test_camera_show_and_bad_size(tmp_path, capsys) -> None:
    camera = _camera_file(tmp_path)
    assert main(["camera", "show", str(camera)]) == 0
    assert "field of view 101.0°" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--size must look like 320x240"):
        main(["camera", "default", "--size", "big"])
