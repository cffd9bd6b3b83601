"""The agent's record types: what perception reports, what a control step decided, and the
run log's typed records (one pydantic model per topic, whose JSON schema the MCAP file
carries and through which ``replay`` reads it back).

σ naming, everywhere in ``robot_agent`` and ``sim``: ``sigma_heading_deg`` (σ of the heading
φ, degrees) and ``sigma_ratio`` (σ of the ratio d), the names of the telemetry wire fields
(``cropfollow.messages.TelemetryBody``, which may not be renamed). The ONNX network's output
tensors keep the exporter's names (``heading_sigma_deg``, ``distance_ratio_sigma``: they are
in every shipped package); ``robot_agent.perception`` maps them once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from cropfollow.messages import SafetyState, System

if TYPE_CHECKING:
    from robot_agent.estimator import EstimatorState
    from robot_agent.safety import SafetyDecision


@dataclass(frozen=True)
class Observation:
    """What perception (camera model, LiDAR fit, or a simulator's stand-in) reports for one
    capture, stamped with the capture time."""

    heading_deg: float
    distance_ratio: float
    sigma_heading_deg: float | None
    sigma_ratio: float | None
    stamp_s: float
    source: str
    # (left, right) row visibility in [0, 1] (robot_agent.row_visibility): is there crop where
    # this result puts each row? None when not measured (no camera geometry, a LiDAR fit)
    row_visibility: tuple[float, float] | None = None
    # whether the visibility came from σ under a closed canopy (robot_agent.row_visibility);
    # None when not measured
    canopy_closed: bool | None = None
    # whether φ and d are trusted from one row when the other is not seen: a network trained
    # on frames with a row missing whose package says so (manifest training "one_row"), or
    # the simulator's oracle; the agent then follows that row instead of coasting
    one_row: bool = False


@dataclass(frozen=True)
class PerceptionResult:
    """The perception model's output for one frame (``Perception.predict``)."""

    heading_deg: float
    distance_ratio: float
    sigma_heading_deg: float | None
    sigma_ratio: float | None
    stamp_s: float  # capture time of the frame
    model_version: str
    row_visibility: tuple[float, float] | None = None  # (left, right), see Observation
    canopy_closed: bool | None = None  # see Observation
    one_row: bool = False  # see Observation

    def observation(self) -> Observation:
        return Observation(
            self.heading_deg,
            self.distance_ratio,
            self.sigma_heading_deg,
            self.sigma_ratio,
            self.stamp_s,
            f"model {self.model_version}",
            self.row_visibility,
            self.canopy_closed,
            self.one_row,
        )


@dataclass
class ControlRecord:
    """One control step: the estimate it used, safety's decision and the commands."""

    stamp_s: float
    state: EstimatorState
    decision: SafetyDecision
    rho_per_m: float
    yaw_rate_ref_radps: float
    speed_mps: float
    mpc_ms: float
    # the yaw rate measured at this step (gyro, or the wheel-speed difference without an
    # IMU); None when the sensor had given nothing
    measured_yaw_rate_radps: float | None = None


def state_sigmas(state: EstimatorState) -> tuple[float, float]:
    """(σ of the heading φ in degrees, σ of the ratio d) from the EKF covariance; d's by
    first-order propagation of d = dL / (dL + dR): ∂d/∂dL = dR / W², ∂d/∂dR = −dL / W²."""
    p = state.covariance
    sigma_heading_deg = math.degrees(math.sqrt(max(float(p[2, 2]), 0.0)))
    w2 = max(state.lane_width_m, 1e-6) ** 2
    j0, j1 = state.d_right_m / w2, -state.d_left_m / w2
    var = j0 * j0 * p[0, 0] + 2.0 * j0 * j1 * p[0, 1] + j1 * j1 * p[1, 1]
    return sigma_heading_deg, math.sqrt(max(float(var), 0.0))


# ---- run-log records: one model per MCAP topic ------------------------------------------


class LogRecord(BaseModel):
    """Every run-log message carries ``seq``, the order the agent produced them in."""

    model_config = ConfigDict(extra="forbid")
    seq: int = Field(ge=0, description="order in which the agent wrote the messages")


class Timestamp(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, lt=1_000_000_000)


class CameraRecord(LogRecord):
    """A kept frame; the fields Foxglove reads as ``foxglove.CompressedImage`` plus ours."""

    model_config = ConfigDict(title="foxglove.CompressedImage")
    timestamp: Timestamp
    frame_id: str
    format: str = Field(description="png: lossless, so a replay sees the pixels the model saw")
    data: str = Field(json_schema_extra={"contentEncoding": "base64"})
    stamp_s: float = Field(description="capture time, monotonic s")
    frame_seq: int


class PerceptionRecord(LogRecord):
    """One perception result and what the estimator made of it."""

    model_config = ConfigDict(title="cropfollow.Perception")
    stamp_s: float = Field(description="capture time, monotonic s")
    source: str
    heading_deg: float | None  # None: the output was not finite
    distance_ratio: float | None
    sigma_heading_deg: float | None
    sigma_ratio: float | None
    outcome: str | None = Field(description="the estimator's verdict; None when refused")
    nis: float | None = Field(description="normalised innovation squared")
    refused: str | None = Field(description="why the output was not given to the estimator")
    # What the agent did with it, for an exact replay (robot_agent.replay). None in logs from
    # before these fields: every result with an outcome was then replayed with its own σ.
    given: bool | None = Field(
        default=None,
        description="given to the estimator (false: not fused, the estimate coasted)",
    )
    given_sigma_heading_deg: float | None = Field(
        default=None, description="the σ of φ the estimator was given (widened from one row)"
    )
    given_sigma_ratio: float | None = Field(default=None, description="and of d")
    rewound: bool = Field(
        default=False, description="a coast began after this result: the estimate was rewound"
    )
    row_visibility: tuple[float, float] | None = Field(
        default=None, description="(left, right) visibility of the rows where it put them"
    )
    canopy_closed: bool | None = None
    one_row: bool = Field(default=False, description="its network is trusted from one row")
    row_alone: bool = Field(default=False, description="fused from the one row it sees")


class InputRecord(LogRecord):
    """One estimator prediction's input u and Δt."""

    model_config = ConfigDict(title="cropfollow.EstimatorInput")
    stamp_s: float
    speed_mps: float
    yaw_rate_radps: float
    dt_s: float = Field(ge=0)
    coasting: bool = Field(
        default=False, description="a row lost with none followed: the gyro less the drift"
    )


class ControlLogRecord(LogRecord):
    """One control step: EKF state, safety decision, curvature and commands."""

    model_config = ConfigDict(title="cropfollow.Control")
    stamp_s: float
    d_left_m: float
    d_right_m: float
    heading_deg: float
    distance_ratio: float
    yaw_rate_radps: float
    sigma_heading_deg: float = Field(ge=0)
    initialised: bool
    safety: SafetyState
    reasons: list[str]
    rho_per_m: float
    yaw_rate_ref_radps: float
    speed_mps: float
    mpc_ms: float
    measured_yaw_rate_radps: float | None = None


class SafetyRecord(LogRecord):
    """A safety state change (``state == "reset"``: an operator's reset)."""

    model_config = ConfigDict(title="cropfollow.SafetyEvent")
    stamp_s: float
    previous: SafetyState
    state: SafetyState | Literal["reset"]
    reasons: list[str]


class RunMeta(LogRecord):
    """What the run was: written first, at seq 0."""

    model_config = ConfigDict(title="cropfollow.RunMeta")
    lane_width_m: float = Field(gt=0, description="the estimator's lane width W, m")
    system: System = "cropfollow"
    use_imu: bool = True
    scenario: str | None = None  # the simulator's scenario name
    seed: int | None = None
    robot: str | None = None  # a real robot's name from its config
    model_version: str | None = None
    agent_version: str | None = None


TOPICS: dict[str, type[LogRecord]] = {
    "/meta": RunMeta,
    "/camera": CameraRecord,
    "/perception": PerceptionRecord,
    "/input": InputRecord,
    "/control": ControlLogRecord,
    "/safety": SafetyRecord,
}


def topic_schema(topic: str) -> dict[str, Any]:
    """The JSON schema of a topic's messages, as the MCAP file stores it."""
    return TOPICS[topic].model_json_schema()
