"""Evaluation: the paper's table on data with known errors, calibration, and the report."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from training.data import LabelRow
from training.evaluate import (
    MOUNT_HEIGHT_BIN_EDGES_M,
    MOUNT_PITCH_BIN_EDGES_DEG,
    L1Stats,
    bin_label,
    breakdown_groups,
    calibration,
    evaluate,
    l1_table,
)


def test_l1_table_on_known_errors() -> None:
    true_h = np.zeros(100)
    pred_h = np.arange(100, dtype=float)  # errors 0..99
    true_d = np.full(100, 0.5)
    pred_d = true_d + np.r_[np.full(50, 0.01), np.full(50, -0.03)]
    tab = l1_table(pred_h, pred_d, true_h, true_d)
    assert tab["heading_deg"] == L1Stats(49.5, 49.5, pytest.approx(94.05))
    assert tab["distance_ratio"].mean == pytest.approx(0.02)
    assert tab["distance_ratio"].median == pytest.approx(0.02)
    assert tab["distance_ratio"].p95 == pytest.approx(0.03)


def test_calibration_counts_errors_within_sigma() -> None:
    err = np.array([0.5, -1.5, 2.5, -0.1])
    c = calibration(err, np.ones(4))
    assert c == {"within_1sigma": 0.5, "within_2sigma": 0.75}


def test_evaluate_writes_the_report(tiny_run, tiny_data, tmp_path) -> None:
    m = evaluate(tiny_run / "checkpoint.pt", tiny_data, tmp_path)
    assert m["split"] == "val" and m["frames"] > 0
    assert set(m["model_l1"]) == {"heading_deg", "distance_ratio"}
    assert "growth_stage=early" in m["breakdown"] or "growth_stage=late" in m["breakdown"]
    assert "sigma_calibration" in m
    report = (tmp_path / "report.md").read_text()
    assert "| median baseline |" in report and "| model |" in report
    for png in ("error_histograms.png", "error_vs_truth.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "metrics.json").read_text())["frames"] == m["frames"]
    full = evaluate(tiny_run / "checkpoint.pt", tiny_data, tmp_path / "all", split="all")
    assert full["frames"] == 72


@pytest.mark.slow  # trains five tiny models
def test_studies_write_their_tables(tiny_data, tmp_path) -> None:
    from training import studies
    from training.train import TrainConfig

    from .conftest import TINY

    base = TrainConfig(
        str(tiny_data), "", TINY, epochs=1, batch_size=16, lr=1e-3, seed=0, augment=False
    )
    rows = studies.data_efficiency(base, tmp_path / "eff", [20, None])
    assert [r["subsample"] for r in rows] == ["frames", "all", "runs", "all"]
    assert rows[0]["images"] == 20 and rows[1]["images"] > 20
    assert (tmp_path / "eff" / "table.md").read_text().startswith("# Study: data-efficiency")
    assert (tmp_path / "eff" / "study.png").is_file()
    rows = studies.growth_stage(base, tmp_path / "gs")
    assert {(r["train"], r["test"]) for r in rows} == {
        (a, b) for a in ("early", "late", "early+late") for b in ("early", "late")
    }


def test_study_budget_sets_epochs_and_eval_data_adds_columns(tiny_data, tmp_path) -> None:
    from training import studies
    from training.train import TrainConfig

    from .conftest import TINY

    base = TrainConfig(
        str(tiny_data), "", TINY, epochs=7, batch_size=16, lr=1e-3, seed=0, augment=False
    )
    assert studies.train_images_for(base) > 20
    assert studies.train_images_for(replace(base, max_images=20)) == 20
    opts = studies.StudyOptions(budget_images=48, eval_data=tiny_data)
    rows = studies.data_efficiency(base, tmp_path / "eff", [20], opts)
    assert [r["subsample"] for r in rows] == ["frames", "runs"]
    # 48 frame-passes over 20 frames: three epochs (not base's seven) of 16 frames each, the
    # budget exactly (whole passes would have made it 60)
    assert [r["epochs"] for r in rows] == [3, 3]
    assert [r["frame_passes"] for r in rows] == [48, 48]
    assert all(r["train_seconds"] > 0 for r in rows)
    # the second dataset is measured whole (all 72 frames), beside the validation runs
    assert [r["eval_frames"] for r in rows] == [72, 72]
    assert all(r["eval_heading_l1_deg"] > 0 and r["eval_distance_l1"] > 0 for r in rows)
    table = (tmp_path / "eff" / "table.md").read_text()
    assert "| epochs | frame_passes | train_seconds | eval_frames |" in table
    assert f"| {rows[0]['train_seconds']:.0f} |" in table  # whole seconds
    assert "every frame of the second dataset" in table
    stored = json.loads((tmp_path / "eff" / "study.json").read_text())
    assert stored["rows"][0]["epochs"] == 3
    # base allows one validated epoch: the same budget is 2.4 passes inside it
    one = studies.data_efficiency(replace(base, epochs=1), tmp_path / "one", [20], opts)
    assert [(r["epochs"], r["frame_passes"]) for r in one] == [(1, 48), (1, 48)]
    history = (tmp_path / "one" / "models" / "frames_20" / "history.jsonl").read_text()
    assert len(history.splitlines()) == 1
    # a study run again reuses finished models, and an interrupted one goes on from the
    # epoch it reached (here: the one-epoch models asked for three)
    mtime = (tmp_path / "one" / "models" / "frames_20" / "checkpoint.pt").stat().st_mtime_ns
    studies.data_efficiency(replace(base, epochs=1), tmp_path / "one", [20], opts)
    assert (tmp_path / "one" / "models" / "frames_20" / "checkpoint.pt").stat().st_mtime_ns == mtime
    more = studies.data_efficiency(replace(base, epochs=3), tmp_path / "one", [20], opts)
    assert [r["epochs"] for r in more] == [3, 3]
    history = (tmp_path / "one" / "models" / "frames_20" / "history.jsonl").read_text()
    assert [json.loads(x)["epoch"] for x in history.splitlines()] == [1, 2, 3]


def test_study_cli_refuses_a_bad_budget_and_eval_folder(tiny_data, tmp_path) -> None:
    from cropfollow_tools.cli import main

    common = ["study", "growth-stage", "--data", str(tiny_data), "--out", str(tmp_path / "s")]
    with pytest.raises(SystemExit, match="--budget-images must be at least 1"):
        main([*common, "--budget-images", "0"])
    with pytest.raises(SystemExit, match=r"holds no labels\.csv"):
        main([*common, "--eval-data", str(tmp_path)])
    assert not (tmp_path / "s").exists()


def test_heldout_suite_loads_and_no_training_suite_uses_it() -> None:
    from sim.scenario import scenario_names, suite

    heldout = suite("heldout")
    names = {s.name for s in heldout}
    # the closed-loop suite holds the perception suite and the fields a new user tried
    fields = {s.name for s in suite("heldout-fields")}
    assert names < fields and fields == {n for n in scenario_names() if n.startswith("heldout-")}
    assert len(names) >= 3 and len(fields) >= 10
    assert not fields & {s.name for s in suite("standard")}
    # Each a different field: row spacing, stage, crop, row shape and light all vary.
    combos = {
        (s.crop.row_spacing_m, s.crop.kind, s.crop.growth_stage, s.rows.shape) for s in heldout
    }
    assert len(combos) == len(heldout)
    assert len({s.crop.row_spacing_m for s in heldout}) == len(heldout)
    assert len({s.lighting.sun_elevation_deg for s in heldout}) > 1
    assert all(s.name.startswith("heldout-") for s in heldout)


def test_bin_label_is_lower_inclusive_and_open_ended() -> None:
    edges = MOUNT_PITCH_BIN_EDGES_DEG
    assert edges == (0.0, 5.0, 10.0)
    assert bin_label(-5.0, edges) == "..0"
    assert bin_label(0.0, edges) == "0..5"
    assert bin_label(9.99, edges) == "5..10"
    assert bin_label(15.0, edges) == "10.."
    assert bin_label(0.25, MOUNT_HEIGHT_BIN_EDGES_M) == "..0.3"
    assert bin_label(0.45, MOUNT_HEIGHT_BIN_EDGES_M) == "0.4..0.5"


def test_breakdown_groups_scenarios_and_mount_bins() -> None:
    rows = [LabelRow(f"images/r{i}.jpg", 0.0, 0.5, str(i), "corn", "late") for i in range(4)]
    extra = {
        "scenario": ["a", "b", "a", ""],
        "camera_pitch_deg": ["-2", "12.5", "3", ""],
        "camera_height_m": ["0.55", "0.35", "0.35", "0.2"],
    }
    g = breakdown_groups(rows, extra)
    assert g["scenario=a"].tolist() == [True, False, True, False]
    assert g["scenario=b"].tolist() == [False, True, False, False]
    assert g["camera_pitch_deg=..0"].tolist() == [True, False, False, False]
    assert g["camera_pitch_deg=0..5"].tolist() == [False, False, True, False]
    assert g["camera_pitch_deg=10.."].tolist() == [False, True, False, False]
    assert g["camera_height_m=0.3..0.4"].tolist() == [False, True, True, False]
    assert [k for k in g if k.startswith("camera_height_m")] == [
        "camera_height_m=..0.3",
        "camera_height_m=0.3..0.4",
        "camera_height_m=0.5..",
    ]
    assert "growth_stage=late" in g and "crop=corn" in g
    # Without the camera columns (a default dataset) there are no mount rows.
    plain = breakdown_groups(rows, {"scenario": extra["scenario"]})
    assert not any(k.startswith("camera_") for k in plain)
    with pytest.raises(ValueError, match=r"camera_pitch_deg of images/r1.jpg must be a number"):
        breakdown_groups(rows, {**extra, "camera_pitch_deg": ["1", "up", "", ""]})


def _with_mounts(src, dst, mounts: dict[str, tuple[str, str]]) -> None:
    """A copy of dataset ``src`` whose labels.csv has camera mount columns per run."""
    shutil.copytree(src, dst)
    with (src / "labels.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        fields = [*(reader.fieldnames or []), "camera_pitch_deg", "camera_height_m"]
        out = [
            {**r, "camera_pitch_deg": mounts[r["run"]][0], "camera_height_m": mounts[r["run"]][1]}
            for r in reader
        ]
    with (dst / "labels.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(out)


def test_evaluate_breaks_down_by_scenario_and_mount(tiny_run, tiny_data, tmp_path) -> None:
    plain = evaluate(tiny_run / "checkpoint.pt", tiny_data, tmp_path / "plain", split="all")
    scen = {k: b["frames"] for k, b in plain["breakdown"].items() if k.startswith("scenario=")}
    assert sum(scen.values()) == 72 and len(scen) == 2
    assert "mount_bin_edges" not in plain
    assert not any(k.startswith("camera_") for k in plain["breakdown"])
    for b in plain["breakdown"].values():
        r = b["baseline_over_model_mean_l1"]["heading_deg"]
        base = b["median_baseline_l1"]["heading_deg"]["mean"]
        assert r == pytest.approx(base / b["heading_deg"]["mean"])

    runs = sorted({r["run"] for r in csv.DictReader((tiny_data / "labels.csv").open())})
    levels = [("-3.0", "0.25"), ("12.0", "0.45")]
    mounts = {run: levels[n % 2] for n, run in enumerate(runs)}
    data = tmp_path / "mounts"
    _with_mounts(tiny_data, data, mounts)
    m = evaluate(tiny_run / "checkpoint.pt", data, tmp_path / "m", split="all")
    assert m["mount_bin_edges"] == {
        "camera_pitch_deg": [0.0, 5.0, 10.0],
        "camera_height_m": [0.3, 0.4, 0.5],
    }
    pitch = {k: b["frames"] for k, b in m["breakdown"].items() if k.startswith("camera_pitch")}
    height = {k: b["frames"] for k, b in m["breakdown"].items() if k.startswith("camera_height")}
    assert set(pitch) == {"camera_pitch_deg=..0", "camera_pitch_deg=10.."}
    assert set(height) == {"camera_height_m=..0.3", "camera_height_m=0.4..0.5"}
    assert sum(pitch.values()) == sum(height.values()) == 72
    # The same model on the same frames: the overall figures do not move.
    assert m["model_l1"] == plain["model_l1"]
    report = (tmp_path / "m" / "report.md").read_text()
    assert "| camera_pitch_deg=10.. |" in report and "| scenario=" in report
    assert "edges camera_pitch_deg: 0, 5, 10" in report


def test_a_package_with_a_one_row_network_is_scored_on_both(tiny_data, tmp_path) -> None:
    """The shipped package carries a one-row network: the report scores it on the same frames
    beside the main one, overall and per scenario; a checkpoint has none and no such part."""
    from pathlib import Path

    from training.data import load_frames, read_labels
    from training.evaluate import Predictor

    models = Path(__file__).resolve().parents[2] / "models"
    package, key = models / "cropfollow-perception-sim-0.4.cfpkg", models / "cropfollow-dev.pub"
    m = evaluate(package, tiny_data, tmp_path, keys=[key], split="all")
    one = m["one_row_network"]
    # its own answers, scored against the same truth: recompute them directly
    predictor = Predictor(package, [key])
    frames = load_frames(tiny_data, read_labels(tiny_data), predictor.spec)
    answers = predictor.one_row(frames)
    assert one["l1"]["heading_deg"]["mean"] == pytest.approx(
        float(np.mean(np.abs(answers["heading_deg"] - frames.heading_deg)))
    )
    # a different network from the main one: its errors are not the main one's
    assert one["l1"]["heading_deg"]["mean"] != pytest.approx(m["model_l1"]["heading_deg"]["mean"])
    assert set(one["by_scenario"]) == {"early-straight", "late-straight"}
    assert sum(b["frames"] for b in one["by_scenario"].values()) == m["frames"] == 72
    assert 0.0 <= one["sigma_calibration"]["distance_ratio"]["within_1sigma"] <= 1.0
    report = (tmp_path / "report.md").read_text()
    assert "## The package's one-row network" in report and "| one-row |" in report
    assert "| late-straight | 36 |" in report
    assert json.loads((tmp_path / "metrics.json").read_text())["one_row_network"]["l1"]


def test_a_checkpoint_has_no_one_row_part(tiny_run, tiny_data, tmp_path) -> None:
    m = evaluate(tiny_run / "checkpoint.pt", tiny_data, tmp_path)
    assert "one_row_network" not in m
    assert "one-row network" not in (tmp_path / "report.md").read_text()
