"""EKF: consistency against its own process model, gating, re-initialisation, latency."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_agent.estimator import (
    ACCEPTED,
    GATED,
    INITIALISED,
    INVALID,
    RESET,
    TOO_OLD,
    ControlInput,
    Ekf,
    Estimator,
    EstimatorConfig,
    Measurement,
    measurement_covariance,
    measurement_residual,
    process,
)

DT = 0.05  # 20 Hz control
W = 0.76


def _drive(seed: int, steps: int, config: EstimatorConfig, q_phi: float, sd: float, sh: float):
    """Truth that follows the filter's own process model (white heading noise of variance
    q_phi per step, lane width fixed), perception every other step with σ as declared."""
    rng = np.random.default_rng(seed)
    est = Estimator(config)
    dl, phi = 0.40, math.radians(3.0)
    nis, err_phi, err_d, sig_phi, sig_d = [], [], [], [], []
    for k in range(steps):
        # a driver weaving about the lane centre
        omega = 2.0 * (1.5 * (dl - W / 2) - phi) + 0.3 * math.sin(0.05 * k)
        v = 0.6
        dl -= v * math.sin(phi) * DT
        phi += omega * DT + rng.normal(0.0, math.sqrt(q_phi))
        est.predict(ControlInput(v, omega), DT)
        if k % 2:
            m = Measurement(
                math.degrees(phi) + rng.normal(0.0, sh),
                dl / W + rng.normal(0.0, sd),
                sigma_heading_deg=sh,
                sigma_ratio=sd,
            )
            r = est.update(m)
            if r.outcome == ACCEPTED:
                nis.append(r.nis)
        s = est.state
        err_phi.append(s.heading_rad - phi)
        err_d.append(s.distance_ratio - dl / W)
        sig_phi.append(math.sqrt(s.covariance[2, 2]))
        sig_d.append(math.sqrt(s.covariance[0, 0]) / W)
    return np.array(nis), np.array(err_phi), np.array(err_d), np.array(sig_phi), np.array(sig_d)


def test_process_model_signs_follow_the_conventions() -> None:
    # φ > 0 (counter-clockwise) moves the robot left: dL shrinks, dR grows
    x = process(np.array([0.38, 0.38, math.radians(10.0), 0.0]), ControlInput(1.0, 0.1), 1.0)
    assert x[0] < 0.38 < x[1] and x[0] + x[1] == pytest.approx(0.76)
    assert x[2] == pytest.approx(math.radians(10.0) + 0.1) and x[3] == pytest.approx(0.1)


def test_normalised_innovation_squared_is_consistent() -> None:
    q_phi = math.radians(0.3) ** 2
    config = EstimatorConfig(
        q_per_step=(1e-10, 1e-10, q_phi, 0.01), q_step_s=DT, lane_width_sigma_m=1e-4
    )
    nis, err_phi, err_d, sig_phi, sig_d = _drive(1, 1600, config, q_phi, sd=0.04, sh=3.0)
    # dL + dR is fixed by the process model and the measurement alike, so the innovation lives
    # in 2 dimensions: a consistent filter's mean NIS is 2 (χ²(2)); 4σ band for ~800 samples
    n = len(nis)
    assert n > 700
    assert abs(nis.mean() - 2.0) < 4.0 * math.sqrt(4.0 / n)
    # the estimate beats a single measurement and its own σ covers the error
    assert np.mean(np.abs(np.degrees(err_phi[100:]))) < 0.6 * 3.0 * math.sqrt(2 / math.pi)
    assert np.mean(np.abs(err_d[100:]) < 2.0 * sig_d[100:]) > 0.9
    assert np.mean(np.abs(err_phi[100:]) < 2.0 * sig_phi[100:]) > 0.9


def test_an_overconfident_filter_fails_the_consistency_check() -> None:
    # the same truth with Q on φ a hundred times too small: the check above must catch it
    q_phi = math.radians(0.3) ** 2
    config = EstimatorConfig(
        q_per_step=(1e-10, 1e-10, q_phi / 100, 0.01), q_step_s=DT, lane_width_sigma_m=1e-4
    )
    nis = _drive(1, 1600, config, q_phi, sd=0.04, sh=3.0)[0]
    assert nis.mean() > 2.0 + 4.0 * math.sqrt(4.0 / len(nis))


def test_gating_rejects_an_outlier_then_resets_after_the_bound() -> None:
    est = Estimator(EstimatorConfig(max_consecutive_rejections=3))
    good = Measurement(2.0, 0.5, 2.0, 0.03)
    assert est.update(good).outcome == INITIALISED
    for _ in range(20):
        est.predict(ControlInput(0.6, 0.0), DT)
        assert est.update(good).outcome == ACCEPTED
    before = est.state
    outlier = Measurement(40.0, 0.1, 2.0, 0.03)
    for _ in range(3):
        est.predict(ControlInput(0.6, 0.0), DT)
        r = est.update(outlier)
        assert r.outcome == GATED and r.nis > 16.27 and not r.used
    assert abs(est.state.heading_deg - before.heading_deg) < 1.0  # not pulled by the outlier
    assert est.consecutive_rejections == 3
    est.predict(ControlInput(0.6, 0.0), DT)
    assert est.update(outlier).outcome == RESET  # the world really changed: follow it
    assert est.state.heading_deg == pytest.approx(40.0) and est.consecutive_rejections == 0
    est.predict(ControlInput(0.6, 0.0), DT)
    assert est.update(outlier).outcome == ACCEPTED


def test_invalid_and_too_old_measurements_are_refused() -> None:
    est = Estimator()
    assert est.update(Measurement(math.nan, 0.5)).outcome == INVALID
    assert est.update(Measurement(0.0, 7.0)).outcome == INVALID
    assert est.update(Measurement(0.0, 0.5)).outcome == INITIALISED
    for _ in range(60):  # 3 s of control steps; the history keeps 1.5 s
        est.predict(ControlInput(0.6, 0.0), DT)
    assert est.update(Measurement(0.0, 0.5), stamp_s=0.5).outcome == TOO_OLD


def test_a_late_measurement_is_fused_at_its_capture_time() -> None:
    """Fusing a frame 0.23 s after it was taken gives the state of fusing it on time."""
    rng = np.random.default_rng(4)
    inputs = [ControlInput(0.6, float(rng.normal(0.0, 0.3))) for _ in range(40)]
    m0 = Measurement(5.0, 0.45, 2.0, 0.03)
    m1 = Measurement(-2.0, 0.52, 2.0, 0.03)
    capture_s = 17 * DT + 0.02  # inside the 18th step

    on_time = Estimator()
    on_time.update(m0)
    for k, u in enumerate(inputs):
        if k == 17:
            on_time.predict(u, 0.02)
            on_time.update(m1)
            on_time.predict(u, DT - 0.02)
        else:
            on_time.predict(u, DT)

    late = Estimator()
    late.update(m0)
    for k, u in enumerate(inputs):
        late.predict(u, DT)
        if k == 21:  # arrives 4 steps later
            assert late.update(m1, stamp_s=capture_s).outcome == ACCEPTED

    naive = Estimator()
    naive.update(m0)
    for k, u in enumerate(inputs):
        naive.predict(u, DT)
        if k == 21:
            naive.update(m1)  # fused as if it were taken now

    a, b, c = on_time.state, late.state, naive.state
    assert a.stamp_s == pytest.approx(b.stamp_s)
    np.testing.assert_allclose([b.d_left_m, b.heading_rad], [a.d_left_m, a.heading_rad], atol=1e-9)
    np.testing.assert_allclose(b.covariance, a.covariance, atol=1e-9)
    assert abs(c.heading_rad - a.heading_rad) > 1e-3  # and ignoring the latency would differ


def test_sigma_gives_the_measurement_covariance_and_lane_width_couples_dl_dr() -> None:
    m = Measurement(0.0, 0.3, sigma_heading_deg=2.0, sigma_ratio=0.02)
    r = measurement_covariance(m, EstimatorConfig())
    assert r[2, 2] == pytest.approx(math.radians(2.0) ** 2)
    assert r[0, 1] < 0.0  # a ratio error moves dL and dR in opposite directions
    assert np.linalg.matrix_rank(r) == 3  # W uncertain: full rank, dL + dR ≈ W softly
    sum_var = np.array([1.0, 1.0, 0.0]) @ r @ np.array([1.0, 1.0, 0.0])
    assert sum_var == pytest.approx(EstimatorConfig().lane_width_sigma_m ** 2)
    paper = measurement_covariance(Measurement(0.0, 0.3), EstimatorConfig())
    np.testing.assert_allclose(np.diag(paper), [0.05, 0.05, 0.05])


def test_ekf_update_equals_filterpys() -> None:
    from filterpy.kalman import ExtendedKalmanFilter

    h = np.hstack([np.eye(3), np.zeros((3, 1))])
    rng = np.random.default_rng(5)
    for _ in range(50):
        a = rng.normal(size=(4, 4))
        x, p = rng.normal(size=4), a @ a.T + 0.01 * np.eye(4)
        b = rng.normal(size=(3, 3))
        r = b @ b.T + 0.01 * np.eye(3)
        z = x[:3] + rng.normal(size=3)
        z[2] = x[2] + rng.uniform(3.0, 3.2)  # a heading residual that must be wrapped
        ref = ExtendedKalmanFilter(dim_x=4, dim_z=3)
        ref.x, ref.P = x.copy(), p.copy()
        ref.update(z, lambda _x: h, lambda s: h @ s, R=r, residual=measurement_residual)
        ours = Ekf(x.copy(), p.copy())
        y, s = ours.innovation(z, r)
        ours.update(y, s, r)
        np.testing.assert_allclose(ours.x, ref.x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-10, atol=1e-14)


def test_a_deep_copy_is_independent_and_goes_on_as_the_original_would() -> None:
    import copy

    est = Estimator(EstimatorConfig())
    est.update(Measurement(2.0, 0.45, 1.0, 0.02), 0.0)
    for k in range(30):
        est.predict(ControlInput(0.6, 0.02), DT)
        if k % 3 == 0:
            est.update(Measurement(1.5, 0.47, 1.0, 0.02), est.stamp_s - 0.04)  # a late frame
    snap = copy.deepcopy(est)
    before = snap.state
    # the original goes on, rewinding into the history both share
    est.update(Measurement(-3.0, 0.52, 1.0, 0.02), est.stamp_s - 0.3)
    est.predict(ControlInput(0.6, -0.1), DT)
    after = snap.state
    assert (after.d_left_m, after.heading_rad, after.stamp_s) == (
        before.d_left_m,
        before.heading_rad,
        before.stamp_s,
    )
    np.testing.assert_array_equal(after.covariance, before.covariance)
    # the copy, given the same inputs, does exactly what the original did
    snap.update(Measurement(-3.0, 0.52, 1.0, 0.02), snap.stamp_s - 0.3)
    snap.predict(ControlInput(0.6, -0.1), DT)
    assert snap.state.heading_rad == est.state.heading_rad
    np.testing.assert_array_equal(snap.state.covariance, est.state.covariance)
    assert snap.state.heading_rad != before.heading_rad


def test_inverse_3x3_and_the_covariance_closed_form() -> None:
    from robot_agent.estimator import inverse_3x3

    rng = np.random.default_rng(9)
    for _ in range(100):
        a = rng.normal(size=(3, 3))
        m = a @ a.T + 0.05 * np.eye(3)
        np.testing.assert_allclose(inverse_3x3(m) @ m, np.eye(3), atol=1e-9)
    with pytest.raises(ValueError, match="singular"):
        inverse_3x3(np.ones((3, 3)))
    cfg = EstimatorConfig()
    m = Measurement(4.0, 0.3, 1.5, 0.04)
    jac = np.array([[W, 0.3, 0.0], [-W, 0.7, 0.0], [0.0, 0.0, 1.0]])
    sig = np.diag([0.04**2, cfg.lane_width_sigma_m**2, math.radians(1.5) ** 2])
    np.testing.assert_allclose(measurement_covariance(m, cfg), jac @ sig @ jac.T, rtol=1e-12)
