"""The perception error model matches the statistics it was fitted to."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cropfollow.stats import poisson_interval
from sim.noise_perception import ErrorComponent, ErrorModel


def test_mixture_matches_median_and_p95() -> None:
    c = ErrorComponent.fit(median_l1=2.0, p95_l1=9.0)
    rng = np.random.default_rng(0)
    wide = rng.uniform(size=400_000) < c.wide_share
    e = np.abs(rng.standard_normal(400_000) * np.where(wide, 4.0 * c.sigma, c.sigma))
    assert np.percentile(e, 95) == pytest.approx(9.0, rel=0.03)
    assert np.median(e) == pytest.approx(2.0, rel=0.02)
    assert ErrorComponent.fit(2.0, 3.0).wide_share == 0.0  # lighter tails than Gaussian: none


def test_from_metrics_reads_an_evaluation_report_and_refuses_others(tmp_path) -> None:
    good = tmp_path / "m.json"
    good.write_text(
        json.dumps(
            {
                "model_l1": {
                    "heading_deg": {"median": 3.0, "p95": 10.0},
                    "distance_ratio": {"median": 0.04, "p95": 0.14},
                }
            }
        )
    )
    m = ErrorModel.from_metrics(good)
    assert 2.0 < m.heading_deg.sigma < 3.0 / 0.6745 and m.ratio.wide_share > 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"frames": 10}))
    with pytest.raises(ValueError, match="model_l1"):
        ErrorModel.from_metrics(bad)


def test_poisson_interval_is_garwoods() -> None:
    lo, hi = poisson_interval(0)
    assert lo == 0.0 and hi == pytest.approx(3.689, abs=1e-3)
    lo, hi = poisson_interval(10)
    assert lo == pytest.approx(4.795, abs=1e-3) and hi == pytest.approx(18.39, abs=1e-2)
