"""Training: the loss falls, checkpoints hold their config, resume and seeds work, DDP runs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from training.train import TrainConfig, load_checkpoint, train

from .conftest import SEEDED_RUN, TINY


def test_tiny_model_trains_and_its_loss_falls(tiny_run) -> None:
    out = tiny_run  # three epochs, no augmentation (conftest.TINY_RUN)
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == [1, 2, 3]
    assert history[-1]["train_loss"] < history[0]["train_loss"] - 0.1
    _, config, state = load_checkpoint(out / "checkpoint.pt")
    assert config.model == TINY and state["epoch"] == 3 and state["val_runs"]
    assert (out / "best.pt").is_file() and json.loads((out / "config.json").read_text())["model"][
        "variant"
    ] == "combined"


def test_select_rows_thins_by_frames_or_by_whole_runs() -> None:
    from training.data import LabelRow
    from training.train import select_rows

    rows = [
        LabelRow(f"r{r}_{i}", 0.0, 0.5, str(r), "corn" if r % 2 else "soybean", "late")
        for r in range(10)
        for i in range(10)
    ]
    base = TrainConfig("d", "o", max_images=25)
    by_frames = select_rows(rows, base)
    by_runs = select_rows(rows, TrainConfig("d", "o", max_images=25, subsample="runs"))
    assert len(by_frames) == len(by_runs) == 25
    assert len({r.run for r in by_frames}) > 5  # frames from nearly every run
    assert len({r.run for r in by_runs}) == 3  # whole runs (the last one cut at the count)
    soy = select_rows(rows, TrainConfig("d", "o", crops=("soybean",)))
    assert len(soy) == 50 and {r.crop for r in soy} == {"soybean"}


def test_milestones_scale_with_epochs() -> None:
    assert TrainConfig("d", "o").milestones() == [40, 45]
    assert TrainConfig("d", "o", epochs=10).milestones() == [8, 9]


def test_resume_continues_and_refuses_a_different_model(
    tiny_data, tiny_run, seeded_run, tmp_path
) -> None:
    with pytest.raises(FileExistsError, match="--resume"):
        train(TrainConfig(str(tiny_data), str(tiny_run), TINY, epochs=3, batch_size=16, lr=1e-3))
    out = tmp_path / "run"
    shutil.copytree(seeded_run, out)  # a finished one-epoch run, resumed to a second epoch
    base = TrainConfig(str(tiny_data), str(out), TINY, **SEEDED_RUN)
    assert load_checkpoint(out / "checkpoint.pt")[2]["epoch"] == 1
    train(TrainConfig(**{**base.__dict__, "epochs": 2}), resume=True)
    assert load_checkpoint(out / "checkpoint.pt")[2]["epoch"] == 2
    other = TrainConfig(
        **{**base.__dict__, "epochs": 3, "model": type(TINY)("separate", 32, 24, True)}
    )
    with pytest.raises(ValueError, match="cannot resume"):
        train(other, resume=True)


def test_same_seed_same_weights(tiny_data, seeded_run, tmp_path) -> None:
    out = tmp_path / "again"
    train(TrainConfig(str(tiny_data), str(out), TINY, **SEEDED_RUN))
    a = load_checkpoint(seeded_run / "checkpoint.pt")[0].state_dict()
    b = load_checkpoint(out / "checkpoint.pt")[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow  # two torch processes start and train: ~20 s on two cores
def test_torchrun_ddp_with_two_cpu_processes(tiny_data, tmp_path) -> None:
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29533",
        "-m",
        "cropfollow_tools.cli",
        "train",
        "--data",
        str(tiny_data),
        "--out",
        str(out),
        "--model",
        "combined",
        "--epochs",
        "1",
        "--batch-size",
        "8",
        "--input-size",
        "32x24",
        "--lr",
        "1e-3",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert len(history) == 1  # rank 0 alone writes


def test_precision_switch_is_validated_and_changes_the_arithmetic(
    tiny_data, seeded_run, tmp_path
) -> None:
    with pytest.raises(ValueError, match="precision must be one of"):
        TrainConfig("d", "o", precision="fp16").uses_bf16()
    assert TrainConfig("d", "o", precision="fp32").uses_bf16() is False
    assert TrainConfig("d", "o", precision="bf16").uses_bf16() is True
    out = tmp_path / "bf16"
    train(TrainConfig(str(tiny_data), str(out), TINY, **{**SEEDED_RUN, "precision": "bf16"}))
    assert json.loads((seeded_run / "config.json").read_text())["precision"] == "fp32"
    assert json.loads((out / "config.json").read_text())["precision"] == "bf16"
    a = load_checkpoint(seeded_run / "checkpoint.pt")[0].state_dict()
    b = load_checkpoint(out / "checkpoint.pt")[0].state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a if a[k].is_floating_point())


def test_an_epoch_of_several_passes_shuffles_each_pass_and_keeps_the_first() -> None:
    from training.train import epoch_order

    one = epoch_order(10, seed=3, epoch=2)
    assert sorted(one) == list(range(10))
    two = epoch_order(10, seed=3, epoch=2, passes=2)
    assert list(two[:10]) == list(one)  # a one-pass run's order is unchanged
    assert sorted(two) == sorted(list(range(10)) * 2)
    assert list(two[10:]) != list(one)  # the second pass is its own shuffle
    with pytest.raises(ValueError, match="passes_per_epoch must be at least 1"):
        epoch_order(10, seed=3, epoch=2, passes=0)
    # an epoch of a set number of frames: whole shuffles, the last one cut short
    cut = epoch_order(10, seed=3, epoch=2, frames=25)
    assert len(cut) == 25 and list(cut[:20]) == list(epoch_order(10, 3, 2, passes=3)[:20])
    assert np.bincount(cut, minlength=10).tolist().count(3) == 5  # half the frames a third time
    assert list(epoch_order(10, seed=3, epoch=2, frames=4)) == list(one[:4])
    with pytest.raises(ValueError, match="frames_per_epoch must be at least 1"):
        epoch_order(10, seed=3, epoch=2, frames=0)
