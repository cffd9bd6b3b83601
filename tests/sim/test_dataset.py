"""Datasets: files, columns, runs, determinism, labels that match annotations, refusal to overwrite."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cropfollow.camera import Camera
from cropfollow.rows import label_from_annotation
from sim.dataset import DatasetError, write_dataset
from sim.scenario import scenario_from_dict


def _scenarios():
    return [
        scenario_from_dict({"base": "early-straight", "rows": {"row_length_m": 12.0}}),
        scenario_from_dict({"base": "late-curved", "rows": {"row_length_m": 12.0}}),
    ]


def test_dataset_files_and_labels(tmp_path) -> None:
    out = tmp_path / "ds"
    n = write_dataset(_scenarios(), 24, out, seed=3, workers=1, frames_per_run=8)
    assert n == 24
    rows = list(csv.DictReader((out / "labels.csv").open()))
    anns = [json.loads(line) for line in (out / "annotations.jsonl").open()]
    assert len(rows) == len(anns) == 24
    assert list(rows[0])[:6] == [
        "image",
        "heading_deg",
        "distance_ratio",
        "run",
        "crop",
        "growth_stage",
    ]
    assert {r["run"] for r in rows} == {"0", "1", "2"}
    assert {r["growth_stage"] for r in rows} == {"early", "late"}
    for r, a in zip(rows, anns, strict=True):
        assert (out / r["image"]).is_file() and a["image"] == r["image"]
        label = label_from_annotation(a, Camera.default())
        assert label.heading_deg == pytest.approx(float(r["heading_deg"]), abs=0.05)
        assert label.distance_ratio == pytest.approx(float(r["distance_ratio"]), abs=0.002)
    headings = np.array([float(r["heading_deg"]) for r in rows])
    assert headings.std() > 3.0  # the zig-zag driver spreads the headings


def test_same_seed_same_dataset_whatever_the_workers(tmp_path) -> None:
    write_dataset(_scenarios(), 10, tmp_path / "a", seed=5, workers=1, frames_per_run=5)
    write_dataset(_scenarios(), 10, tmp_path / "b", seed=5, workers=2, frames_per_run=5)
    assert (tmp_path / "a" / "labels.csv").read_text() == (
        tmp_path / "b" / "labels.csv"
    ).read_text()
    name = "images/r0001_f00002.jpg"
    assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_refuses_to_overwrite_a_dataset(tmp_path) -> None:
    out = tmp_path / "ds"
    write_dataset(_scenarios(), 4, out, seed=1, workers=1, frames_per_run=4)
    before = (out / "labels.csv").read_text()
    with pytest.raises(DatasetError, match="already holds a dataset"):
        write_dataset(_scenarios(), 4, out, seed=2, workers=1)
    assert (out / "labels.csv").read_text() == before
    with pytest.raises(DatasetError, match="--count must be positive"):
        write_dataset(_scenarios(), 0, tmp_path / "x", seed=1)


def test_zigzag_driver_weaves_and_also_drives_straight() -> None:
    import math

    from sim.dataset import MAX_HEADING_DEG, ZigZagDriver

    rng = np.random.default_rng(5)
    driver = ZigZagDriver(rng, speed_mps=0.6)
    dt, lateral, heading = 0.02, 0.0, 0.0
    headings, laterals = [], []
    for _ in range(60_000):  # 720 m of a kinematic unicycle
        v, omega = driver.command(lateral, heading, dt)
        heading += omega * dt
        lateral += v * math.sin(heading) * dt
        headings.append(math.degrees(heading))
        laterals.append(lateral)
    h = np.abs(np.array(headings))
    assert h.max() <= MAX_HEADING_DEG + 3.0 and np.percentile(h, 95) > 12.0  # it weaves wide
    assert np.mean(h < 2.5) > 0.12  # and spends real time near straight, not just crossing 0°
    assert np.max(np.abs(laterals)) < 0.3
