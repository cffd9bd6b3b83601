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


# -- the conditional model ---------------------------------------------------------------


def _bin(condition: str, frames: int, ratio_bias: float, sigma_core: float, sigma_wide: float):
    out = {"median": 0.02, "p95": 0.08, "bias": ratio_bias}
    out |= {"sigma_core": sigma_core, "sigma_wide": sigma_wide}
    heading = {"median": 1.0, "p95": 4.0, "bias": 0.0, "sigma_core": 1.5, "sigma_wide": 1.5}
    return {
        "crop": "corn",
        "growth_stage": "late",
        "condition": condition,
        "frames": frames,
        "heading_deg": heading,
        "distance_ratio": out,
    }


def _conditional(tmp_path, bins) -> ErrorModel:  # type: ignore[no-untyped-def]
    path = tmp_path / "errors.json"
    path.write_text(
        json.dumps(
            {
                "model_l1": {
                    "heading_deg": {"median": 3.0, "p95": 10.0},
                    "distance_ratio": {"median": 0.04, "p95": 0.14},
                },
                "conditional": {"format": 1, "bins": bins},
            }
        )
    )
    return ErrorModel.from_metrics(path)


class _World:
    """What NoisePerceiver asks of a world: the truth now and the scenario's crop."""

    def __init__(self) -> None:
        from sim.scenario import load_scenario

        self.scenario = load_scenario("late-straight")

    def truth(self, annotation: bool = False):  # type: ignore[no-untyped-def]
        from types import SimpleNamespace

        return SimpleNamespace(heading_deg=0.0, distance_ratio=0.5)


def _draws(model: ErrorModel, condition: str, n: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    from robot_agent.hardware import CameraFrame
    from sim.noise_perception import NoisePerceiver

    p = NoisePerceiver(_World(), model, np.random.default_rng(3), conditions=lambda: condition)
    pixels = np.zeros((0, 0, 3), np.uint8)
    obs = [p(CameraFrame(pixels, 0.05 * i, i)) for i in range(n)]  # 20 FPS
    return np.array([o.distance_ratio - 0.5 for o in obs]), np.array([o.sigma_ratio for o in obs])


def test_a_conditional_model_draws_each_conditions_bias_and_reported_sigma(tmp_path) -> None:
    # in a gap the network sits 0.2 off and still reports a small σ: the model must too
    model = _conditional(
        tmp_path,
        [
            _bin("gap", 200, 0.20, 0.03, 0.04),
            _bin("clear", 500, 0.0, 0.02, 0.09),
            _bin("*", 700, 0.05, 0.02, 0.09),
        ],
    )
    assert model.conditional and "3 bins" not in model.describe()
    err, sigma = _draws(model, "gap")
    assert err.mean() == pytest.approx(0.20, abs=0.01)
    assert set(np.round(sigma, 6)) <= {0.03, 0.04} and (sigma == 0.03).mean() > 0.7
    err, sigma = _draws(model, "clear")
    assert err.mean() == pytest.approx(0.0, abs=0.01) and set(np.round(sigma, 6)) <= {0.02, 0.09}
    # (the AR(1) filter mixes the components, which widens the median a little)
    assert np.median(np.abs(err)) == pytest.approx(0.02, rel=0.2)


def test_a_thin_bin_falls_back_to_the_crop_and_stage_then_to_the_overall(tmp_path) -> None:
    model = _conditional(
        tmp_path, [_bin("gap", 10, 0.20, 0.03, 0.04), _bin("*", 700, 0.05, 0.02, 0.09)]
    )
    err, _ = _draws(model, "gap")  # 10 frames fit no p95: (corn, late, *) instead
    assert err.mean() == pytest.approx(0.05, abs=0.01)
    only_gap = _conditional(tmp_path, [_bin("gap", 10, 0.20, 0.03, 0.04)])
    err, sigma = _draws(only_gap, "weeds")  # nothing fitted: the overall errors, no bias
    assert err.mean() == pytest.approx(0.0, abs=0.01)
    assert np.median(np.abs(err)) == pytest.approx(0.04, rel=0.2)
    assert sigma.min() == pytest.approx(only_gap.ratio.sigma)


def test_an_unconditional_model_draws_exactly_as_before(tmp_path) -> None:
    """The plain metrics file's model: same draws from the same generator as the mixture
    alone (no condition is looked up, no bias added, σ of the component drawn)."""
    model = _conditional(tmp_path, [])
    assert not model.conditional
    err, sigma = _draws(model, "never asked", n=50)
    rng, state, want = np.random.default_rng(3), [0.0, 0.0], []
    for _ in range(50):
        for i, c in enumerate((model.heading_deg, model.ratio)):
            s = c.sigma * (4.0 if rng.uniform() < c.wide_share else 1.0)
            state[i] = 0.6 * state[i] + np.sqrt(1 - 0.36) * s * rng.standard_normal()
            if i == 1:
                want.append((state[i], s))
    np.testing.assert_allclose(err, [w[0] for w in want], atol=1e-12)
    np.testing.assert_allclose(sigma, [w[1] for w in want])


def test_a_broken_conditional_block_is_refused_with_the_fix(tmp_path) -> None:
    with pytest.raises(ValueError, match="fit it again with `cropfollow sim fit-errors`"):
        _conditional(tmp_path, [{"crop": "corn", "growth_stage": "late", "condition": "gap"}])
    with pytest.raises(ValueError, match="condition 'fog' is not one of"):
        _conditional(tmp_path, [_bin("fog", 100, 0.0, 0.02, 0.02)])


def test_a_bins_errors_persist_for_its_fitted_time_whatever_the_frame_rate(tmp_path) -> None:
    slow = _bin("clear", 500, 0.0, 0.02, 0.02)
    slow["distance_ratio"]["correlation_s"] = 0.5  # e^(−0.05/0.5) = 0.905 a frame at 20 FPS
    err, _ = _draws(_conditional(tmp_path, [slow]), "clear", n=20000)
    assert np.corrcoef(err[:-1], err[1:])[0, 1] == pytest.approx(0.905, abs=0.02)
    plain = _bin("clear", 500, 0.0, 0.02, 0.02)  # no fitted persistence: 0.6 a frame
    err, _ = _draws(_conditional(tmp_path, [plain]), "clear", n=20000)
    assert np.corrcoef(err[:-1], err[1:])[0, 1] == pytest.approx(0.6, abs=0.03)


def test_frames_with_a_leaf_over_the_lens_draw_the_occluded_bin_where_one_was_fitted(
    tmp_path,
) -> None:
    from sim.noise_perception import NoisePerceiver
    from sim.scenario import scenario_from_dict
    from sim.world import SimWorld

    sc = scenario_from_dict(
        {
            "base": "late-straight",
            "gaps": {"rate_per_m": 0.0, "long_rate_per_m": 0.0},
            "camera": {"leaf_over_lens_per_min": 30.0},
        }
    )

    def errors(model: ErrorModel) -> tuple[np.ndarray, np.ndarray, dict]:
        world = SimWorld(sc, render_frames=False, frame_events=True)
        p = NoisePerceiver(world, model, np.random.default_rng(5))
        err, leaf = [], []
        for _ in range(3000):
            world.step()
            frame = world.camera.read()
            if frame is not None:
                obs = p(frame)
                err.append(obs.distance_ratio - world.truth().distance_ratio)
                leaf.append(world.frame_effects.lens_leaf is not None)
        return np.array(err), np.array(leaf), p.conditions_seen

    fitted = _conditional(
        tmp_path, [_bin("occluded", 100, 0.2, 0.01, 0.02), _bin("clear", 500, 0.0, 0.01, 0.02)]
    )
    assert fitted.occlusion_fitted
    err, leaf, seen = errors(fitted)
    assert leaf.sum() > 40 and seen["occluded"] == leaf.sum() and seen["clear"] == (~leaf).sum()
    assert err[leaf].mean() == pytest.approx(0.2, abs=0.02)
    assert abs(err[~leaf].mean()) < 0.02
    # fitted before the condition: a leaf's frames keep the bin they were fitted in
    older = _conditional(tmp_path, [_bin("clear", 500, 0.0, 0.01, 0.02)])
    assert not older.occlusion_fitted
    err, leaf, seen = errors(older)
    assert set(seen) == {"clear"} and abs(err[leaf].mean()) < 0.02
