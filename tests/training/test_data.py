"""Datasets: run splits, label mirroring, augmentations, and bad folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from training.data import DataError, LabelRow, augment, read_labels, split_by_run


def _rows(runs: int, per_run: int) -> list[LabelRow]:
    return [
        LabelRow(f"r{r}_f{i}.jpg", float(i), 0.5, str(r), "corn", "late")
        for r in range(runs)
        for i in range(per_run)
    ]


def test_split_is_by_run_at_the_papers_share() -> None:
    rows = _rows(30, 10)
    train, val = split_by_run(rows, seed=3)
    assert {r.run for r in train}.isdisjoint({r.run for r in val})
    assert len({r.run for r in val}) == 5  # 17% of 30 runs
    assert len(train) + len(val) == len(rows)
    assert split_by_run(rows, seed=3) == (train, val)
    assert split_by_run(rows, seed=4)[1] != val


def test_flip_mirrors_labels_and_image() -> None:
    img = torch.zeros(64, 8, 10, 3, dtype=torch.uint8)
    img[:, :, :3] = 200  # bright on the left
    heading = torch.full((64,), 12.0)
    ratio = torch.full((64,), 0.3)
    out, h, d = augment(img, heading, ratio, torch.Generator().manual_seed(0))
    flipped = h < 0
    assert 10 < int(flipped.sum()) < 54
    assert torch.all(h[flipped] == -12.0) and torch.allclose(d[flipped], torch.tensor(0.7))
    assert torch.all(h[~flipped] == 12.0) and torch.allclose(d[~flipped], torch.tensor(0.3))
    left = out[:, :, :3].mean(dim=(1, 2, 3))
    right = out[:, :, -3:].mean(dim=(1, 2, 3))
    assert torch.all(right[flipped] > left[flipped]) and torch.all(left[~flipped] > right[~flipped])
    assert out.shape == img.shape and float(out.min()) >= 0 and float(out.max()) <= 255


def test_bad_folders_say_what_is_wrong(tmp_path) -> None:
    with pytest.raises(DataError, match=r"has no labels.csv"):
        read_labels(tmp_path)
    (tmp_path / "labels.csv").write_text("image,heading\nx.jpg,1\n")
    with pytest.raises(DataError, match="needs the columns"):
        read_labels(tmp_path)
    (tmp_path / "labels.csv").write_text("image,heading_deg,distance_ratio\nx.jpg,abc,0.5\n")
    with pytest.raises(DataError, match=r"labels.csv:2"):
        read_labels(tmp_path)
    (tmp_path / "labels.csv").write_text("image,heading_deg,distance_ratio\nrunA_1.jpg,1,0.5\n")
    assert read_labels(tmp_path)[0].run == "runA"
    assert np.isfinite(read_labels(tmp_path)[0].heading_deg)


def test_a_split_column_fixes_the_split(tmp_path: Path) -> None:
    lines = ["image,heading_deg,distance_ratio,run,split"]
    lines += [f"a{i}.jpg,0,0.5,{i % 4},{'val' if i % 4 == 1 else 'train'}" for i in range(12)]
    (tmp_path / "labels.csv").write_text("\n".join(lines) + "\n")
    train, val = split_by_run(read_labels(tmp_path), seed=0)
    assert {r.run for r in val} == {"1"} and len(train) == 9
    assert split_by_run(read_labels(tmp_path), seed=5) == (train, val)  # the seed is ignored


def test_a_split_column_on_some_rows_only_is_refused(tmp_path: Path) -> None:
    lines = ["image,heading_deg,distance_ratio,run,split", "a.jpg,0,0.5,0,val", "b.jpg,0,0.5,1,"]
    (tmp_path / "labels.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="some rows only"):
        read_labels(tmp_path)
    (tmp_path / "labels.csv").write_text(
        "image,heading_deg,distance_ratio,split\na.jpg,0,0.5,test\n"
    )
    with pytest.raises(DataError, match="train or val"):
        read_labels(tmp_path)


def test_merge_keeps_the_base_validation_runs(tmp_path: Path) -> None:
    from training.data import merge_datasets

    for name, runs in (("a", 6), ("b", 3)):
        (tmp_path / name).mkdir()
        lines = ["image,heading_deg,distance_ratio,run"]
        lines += [f"images/{name}{r}_{i}.jpg,{i},0.5,{r}" for r in range(runs) for i in range(2)]
        (tmp_path / name / "labels.csv").write_text("\n".join(lines) + "\n")
    _, base_val = split_by_run(read_labels(tmp_path / "a"), seed=0)
    n_train, n_val = merge_datasets(tmp_path / "a", [tmp_path / "b"], tmp_path / "m", seed=0)
    merged = read_labels(tmp_path / "m")
    train, val = split_by_run(merged, seed=99)
    assert (n_train, n_val) == (len(train), len(val)) == (12 + 6 - len(base_val), len(base_val))
    assert sorted(r.image for r in val) == sorted(f"d0/{r.image}" for r in base_val)
    assert len({r.run for r in merged}) == 9  # run 0 of a and run 0 of b stay apart
    assert (tmp_path / "m" / "d1").resolve() == (tmp_path / "b").resolve()
    with pytest.raises(DataError, match="not empty"):
        merge_datasets(tmp_path / "a", [tmp_path / "b"], tmp_path / "m")
