"""Fitting the conditional error model: per bin bias, spread and reported σ, end to end with
the shipped network on rendered frames."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.error_fit import FrameErrors, collect, fit, write
from sim.noise_perception import ErrorModel
from sim.scenario import scenario_from_dict


def _errors(n_clear: int = 600, n_gap: int = 200) -> FrameErrors:
    rng = np.random.default_rng(0)
    e = FrameErrors()
    for cond, n, bias, spread, sigma in (
        ("clear", n_clear, 0.0, 0.03, 0.05),
        ("gap", n_gap, 0.15, 0.01, 0.02),  # off and sure of it
    ):
        e.crop += ["corn"] * n
        e.stage += ["late"] * n
        e.condition += [cond] * n
        e.heading_err_deg += list(rng.normal(1.0, 2.0, n))
        # AR(1) at 20 FPS with a 0.1 s time constant: ρ = e^(−0.5) from frame to frame
        rho, ar = math.exp(-0.05 / 0.1), np.zeros(n)
        for i in range(n):
            ar[i] = (rho * ar[i - 1] if i else 0.0) + math.sqrt(1 - rho**2) * rng.normal()
        e.ratio_err += list(bias + spread * ar)
        e.run += [len(e.run)] * n  # one run per condition
        e.stamp_s += list(0.05 * np.arange(n))
        e.heading_sigma_deg += [2.0] * n
        e.ratio_sigma += [sigma] * n
    return e


def test_fit_recovers_each_bins_bias_spread_and_reported_sigma(tmp_path) -> None:
    content = fit(_errors(), "test.cfpkg", ["a"])
    bins = {b["condition"]: b for b in content["conditional"]["bins"]}
    assert set(bins) == {"*", "clear", "gap"} and bins["*"]["frames"] == 800
    gap, clear = bins["gap"]["distance_ratio"], bins["clear"]["distance_ratio"]
    assert gap["bias"] == pytest.approx(0.15, abs=0.003)
    assert gap["median"] == pytest.approx(0.01 * 0.6745, rel=0.15)
    assert clear["median"] == pytest.approx(0.03 * 0.6745, rel=0.1)
    assert gap["sigma_core"] == 0.02 and clear["sigma_core"] == 0.05
    assert clear["correlation_s"] == pytest.approx(0.1, rel=0.25)
    assert bins["clear"]["heading_deg"]["correlation_s"] < 0.02  # white: nothing persists
    assert bins["clear"]["heading_deg"]["bias"] == pytest.approx(1.0, abs=0.25)
    # the overall errors as `cropfollow evaluate` reports them: |e|, not centred
    assert content["model_l1"]["distance_ratio"]["median"] > gap["median"]
    path = tmp_path / "errors.json"
    write(content, path)
    model = ErrorModel.from_metrics(path)
    assert model.conditional and model.for_frame("corn", "late", "gap").ratio.bias == gap["bias"]
    assert model.for_frame("soybean", "late", "gap") == model.overall  # never fitted


def test_too_few_frames_are_refused() -> None:
    with pytest.raises(ValueError, match="fitting needs at least"):
        fit(_errors(10, 5), "m", ["a"])


def test_a_folder_is_not_an_error_model_file(tmp_path) -> None:
    with pytest.raises(ValueError, match="is a folder"):
        write({"x": 1}, tmp_path)


def test_the_shipped_network_on_an_oracle_run_end_to_end(tmp_path) -> None:
    """3 m of a gappy row: every rendered frame measured, the file a --metrics file."""
    sc = scenario_from_dict({"base": "late-gaps", "rows": {"row_length_m": 8.0}})
    errors = collect([sc], seeds=[100], distance_m=3.0)
    assert 80 <= len(errors) <= 120  # 5 s at 20 FPS, every frame the agent read
    assert set(errors.condition) <= {"clear", "gap"} and set(errors.crop) == {"corn"}
    # the shipped network is better than a tenth of a lane and 10° on the median frame
    assert np.median(np.abs(errors.ratio_err)) < 0.1
    assert np.median(np.abs(errors.heading_err_deg)) < 10.0
    assert all(s > 0 for s in errors.ratio_sigma)
    path = tmp_path / "e.json"
    write(fit(errors, "sim-0.2", [sc.name]), path)
    assert json.loads(path.read_text())["conditional"]["frames"] == len(errors)
    assert ErrorModel.from_metrics(path).conditional
