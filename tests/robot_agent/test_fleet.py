"""FleetReporter: telemetry carries the measured yaw rate and the EKF's σ, stamped with the
time of its measurement; safety states map to robot modes once; causes are the wire's."""

from __future__ import annotations

import math
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from cropfollow.messages import Command, StatusBody, TelemetryBody
from robot_agent.estimator import EstimatorState
from robot_agent.fleet import FleetReporter
from robot_agent.link import Outbox
from robot_agent.records import ControlRecord, state_sigmas
from robot_agent.safety import SafetyDecision


class _Agent:
    def __init__(self, rec: ControlRecord) -> None:
        self.last_record = rec


def _record(stamp_s: float, state: str = "slow") -> ControlRecord:
    cov = np.diag([0.01, 0.01, math.radians(2.0) ** 2, 0.1])
    st = EstimatorState(stamp_s, 0.30, 0.46, math.radians(3.0), 0.2, cov, True)
    return ControlRecord(
        stamp_s,
        st,
        SafetyDecision(state, (), 0.5),
        0.1,
        0.06,
        0.3,
        1.0,
        0.25,  # type: ignore[arg-type]
    )


def _started(tmp_path) -> tuple[FleetReporter, Outbox]:
    outbox = Outbox(tmp_path / "outbox.db")
    fleet = FleetReporter(outbox, "m1", "test")
    cmd = Command(
        id="c1",
        name="start_run",
        args={
            "run_id": "r1",
            "field_id": 1,
            "row": "3",
            "speed_mps": 0.5,
            "growth_stage": "late",
            "system": "cropfollow",
        },
        issued_utc=datetime.now(UTC),
    )
    assert fleet.handle(cmd).state == "done" and fleet.take_run() is not None
    return fleet, outbox


def test_telemetry_sends_the_gyro_rate_and_sigma_at_the_measurement_time(tmp_path) -> None:
    fleet, outbox = _started(tmp_path)
    rec = _record(10.0)
    before = datetime.now(UTC)
    fleet.step(12.5, _Agent(rec), 4.0)  # the record is 2.5 s old when reported
    (tel,) = [e for e in outbox.pending() if isinstance(e.body, TelemetryBody)]
    body = tel.body
    assert isinstance(body, TelemetryBody)
    assert body.yaw_rate_dps == pytest.approx(math.degrees(0.25))  # measured, not 0.06 · k
    assert body.sigma_heading_deg == pytest.approx(2.0)
    _, sr = state_sigmas(rec.state)
    assert body.sigma_ratio == pytest.approx(sr) and 0.0 < sr < 0.2
    assert body.safety == "slow" and fleet.mode == "slow"
    age = before - tel.time_utc
    assert timedelta(seconds=2.4) < age < timedelta(seconds=2.6)
    status = [e for e in outbox.pending() if isinstance(e.body, StatusBody)]
    assert status and abs(status[-1].time_utc - before) < timedelta(seconds=1)


def test_ratio_sigma_follows_the_covariance() -> None:
    cov = np.diag([0.02**2, 0.03**2, 0.01, 0.1])
    cov[0, 1] = cov[1, 0] = -0.5 * 0.02 * 0.03  # the two distances are anti-correlated
    st = EstimatorState(0.0, 0.30, 0.46, 0.0, 0.0, cov, True)
    # numerically (first order holds for σ of a few cm): d = dL / (dL + dR) under the covariance of (dL, dR)
    rng = np.random.default_rng(0)
    x = rng.multivariate_normal([st.d_left_m, st.d_right_m], st.covariance[:2, :2], 200_000)
    d = x[:, 0] / x.sum(axis=1)
    assert state_sigmas(st)[1] == pytest.approx(float(np.std(d)), rel=0.03)


def test_intervention_causes_are_the_wire_s(tmp_path) -> None:
    fleet, outbox = _started(tmp_path)
    fleet.intervention(3.0, "stalled", "perception stale")
    with pytest.raises(ValueError, match="unknown intervention cause"):
        fleet.intervention(3.0, "stopped: perception stale")  # type: ignore[arg-type]
    bodies = [e.body for e in outbox.pending() if e.body.kind == "intervention"]
    assert [(b.cause, b.note) for b in bodies] == [("stalled", "perception stale")]  # type: ignore[union-attr]
