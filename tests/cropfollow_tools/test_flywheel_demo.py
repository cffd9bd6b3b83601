"""The flywheel demo: clips become labels through the labelling API, a dataset, a fine-tuned
model judged on held-out field frames and rolled out to a canary; a smaller version (slow)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from cropfollow_tools.flywheel_demo import FlywheelOptions, flywheel_demo, split_held_out
from training.data import read_labels, split_by_run


def _labels(folder: Path, runs: list[str]) -> None:
    folder.mkdir(parents=True)
    (folder / "images").mkdir()
    with (folder / "labels.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "heading_deg", "distance_ratio", "run"])
        for k, run in enumerate(runs):
            w.writerow([f"images/{k}.jpg", 1.0, 0.5, run])


def test_whole_runs_are_held_out_and_training_validates_on_them(tmp_path: Path) -> None:
    _labels(tmp_path / "d", ["a", "a", "b", "b", "c", "d", "d"])
    n_train, n_val = split_held_out(tmp_path / "d", tmp_path / "held")
    assert (n_train, n_val) == (5, 2)  # a quarter of four runs: one, the last ("d")
    train, val = split_by_run(read_labels(tmp_path / "d"), seed=0)
    assert {r.run for r in val} == {"d"} and "d" not in {r.run for r in train}
    held = read_labels(tmp_path / "held")
    assert {r.run for r in held} == {"d"} and (tmp_path / "held" / "images").is_dir()


def test_one_run_cannot_be_held_out(tmp_path: Path) -> None:
    _labels(tmp_path / "d", ["a", "a"])
    with pytest.raises(RuntimeError, match="at least 2"):
        split_held_out(tmp_path / "d", tmp_path / "held")


@pytest.mark.slow  # rows with the model, labelling, a CPU fine-tune and a rollout: minutes
def test_the_flywheel_goes_round_once(tmp_path: Path) -> None:
    lines: list[str] = []
    o = FlywheelOptions(robots=1, rows_before=2, rows_after=1, row_length_m=15.0, epochs=1)
    figures = flywheel_demo(tmp_path / "fw", o, log=lines.append)
    text = "\n".join(lines)
    labelling = figures["labelling"]
    assert labelling["frames"] >= 20, text
    # the server's labels through the geometry are the simulator's truth
    assert labelling["max_heading_err_deg"] < 0.05 and labelling["max_ratio_err"] < 0.002
    assert figures["dataset"]["held_out"] > 0 and figures["dataset"]["train"] > 0
    models = figures["models"]
    assert models["held_out_frames"] == figures["dataset"]["held_out"]
    assert {"heading_deg", "distance_ratio"} <= set(models["fine_tuned"])
    # the fine-tuned package keeps the shipped one-row network beside its own
    from cropfollow.modelpack import load_public_key, open_package
    from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL

    shipped = open_package(DEFAULT_MODEL, [load_public_key(DEFAULT_KEY)])
    tuned = open_package(
        Path(models["package"]), [load_public_key(tmp_path / "fw" / "signer" / "flywheel.pub")]
    )
    assert tuned.one_row_network_bytes() == shipped.one_row_network_bytes() is not None
    assert tuned.network_bytes() != shipped.network_bytes()
    for name, d in models["fine_tuned_minus_shipped"].items():
        # the paired difference is the two means' difference, inside its own interval
        gap = models["fine_tuned"][name] - models["shipped"][name]
        assert d["mean"] == pytest.approx(gap, abs=1e-4) and d["low"] <= d["mean"] <= d["high"]
    assert figures["rollout"]["state"] in ("completed", "halted"), figures["rollout"]
    versions = {g["model_version"] for g in figures["m_per_intervention"]}
    assert "sim-0.4" in versions  # the shipped model's
    if figures["rollout"]["state"] == "completed":
        assert o.version in versions, text
    assert json.loads((tmp_path / "fw" / "flywheel.json").read_text()) == figures
