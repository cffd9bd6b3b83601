"""Small generated data and a tiny trained model, shared by the training tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.dataset import write_dataset
from sim.scenario import scenario_from_dict
from training.model import ModelConfig
from training.train import TrainConfig, train

TINY = ModelConfig("combined", 32, 24, sigma=True)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "ds"
    scenarios = [
        scenario_from_dict({"base": "early-straight", "rows": {"row_length_m": 14.0}}),
        scenario_from_dict({"base": "late-straight", "rows": {"row_length_m": 14.0}}),
    ]
    write_dataset(scenarios, 72, out, seed=11, workers=1, frames_per_run=12)
    return out


# The training runs the tests share: each costs seconds on two cores, so one run serves every
# test that only needs *a* trained model or a run of a known config.
TINY_RUN = {"epochs": 3, "batch_size": 16, "lr": 1e-3, "seed": 0}
SEEDED_RUN = {"epochs": 1, "batch_size": 16, "lr": 1e-3, "seed": 7, "precision": "fp32"}


@pytest.fixture(scope="session")
def tiny_run(tiny_data, tmp_path_factory) -> Path:
    """Three epochs: the loss test, evaluation and export use it."""
    out = tmp_path_factory.mktemp("run") / "run"
    train(TrainConfig(str(tiny_data), str(out), TINY, **TINY_RUN))
    return out


@pytest.fixture(scope="session")
def seeded_run(tiny_data, tmp_path_factory) -> Path:
    """One FP32 epoch at seed 7: the seed, precision and resume tests train against it."""
    out = tmp_path_factory.mktemp("seeded") / "run"
    train(TrainConfig(str(tiny_data), str(out), TINY, **SEEDED_RUN))
    return out
