"""Evaluation: the paper's table on data with known errors, calibration, and the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.evaluate import L1Stats, calibration, evaluate, l1_table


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
