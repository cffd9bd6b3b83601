"""The agent: perception → estimator → controller → drive, watched by safety, behind the
hardware Protocols.

One class, ``Agent``, owns the wiring and the timing; the stages own nothing but their maths.
Two clocks drive it (DESIGN.md, "The agent loop"):

- lock-step: the simulator calls ``tick()`` after every physics step. A frame's perception
  result is computed at once but released ``perception_latency_s`` after the frame's capture
  (one inference at a time; frames that arrive while it is busy are dropped, as on the
  robot), so runs are deterministic and latency is modelled explicitly.
- real time: ``run_realtime`` starts a perception thread (camera rate) and a control thread
  (estimator predict, safety, MPC at ``control_hz``; yaw-rate PID at ``pid_hz``) on the
  hardware's clock. Sensor reads and inference run outside the agent's lock; the rest under
  it (the run log has its own lock).

Both clocks share one scheduling core: ``_read_capture`` (the primary sensor),
``_observe_capture`` (safety's liveness and frozen-sensor digest), ``_perceive`` and
``_control_slot`` (predict, safety and MPC when due, then the PID). The record types are in
``robot_agent.records``; the robot process around the agent is ``robot_agent.robot``.

A perception result that does not see a row (``Observation.row_visibility``,
``robot_agent.row_visibility``; under a closed canopy also one whose σ of d is only *unsure*
against the row's own level, ``CanopySigmaReference``, which safety counts as part of a
miss) is not fused: in a long gap the network's φ and d are guesses (d near ½, φ off by
several degrees) with a σ that looks confident, so the EKF coasts on the
encoders and the gyro instead, and safety slows and then asks for help
(``robot_agent.safety``). The network's φ bends already as a gap comes into view, seconds
before the check (which looks at the near rows) misses the row; so when safety declares a
row lost, the estimate is rewound ``REWIND_S`` (to a copy kept then) and the encoder and gyro
inputs since are replayed without the measurements. The rewound estimate takes its heading
from the row memory's lane line where one can be fitted (``robot_agent.row_memory``); such a
coast, with the canopy open, may go on for 5.5 m before safety asks, any other for 2 m
(``SafetyConfig.blind_help_after_line_m``, ``Safety.coast_from_line``). After an operator's reset the robot
starts from where the person put it (the lane centre, along the row: the estimator's prior),
so a restart in a gap coasts from there; otherwise the first result starts the estimate.

A control step also runs at once when a perception result has just been fused, so a frame
reaches the motors after its inference, not after the next 20 Hz slot (DESIGN.md's ≤ 50 ms
frame-to-command budget), and the next slot comes a period after it. Either way the estimator predicts at the control rate with v from
the wheel encoders and ω from the gyro (or, without an IMU, from the wheel-speed difference over the effective skid
track), fuses each perception result at its capture time, and the PID tracks ω = ρ·v.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from cropfollow.messages import System
from robot_agent.controller import Mpc, MpcConfig, ReferenceLine, YawRatePid
from robot_agent.estimate_track import EstimateTrack
from robot_agent.estimator import (
    GATED,
    LANE_WIDTH_M,
    ControlInput,
    Estimator,
    EstimatorConfig,
    Measurement,
    UpdateResult,
)
from robot_agent.hardware import (
    Camera,
    CameraFrame,
    Clock,
    Drive,
    Imu,
    Lidar,
    LidarScan,
    Odometry,
)
from robot_agent.lidar_rows import LIDAR_FORWARD_M, RowPrior, fit_rows
from robot_agent.records import ControlRecord, Observation
from robot_agent.row_curvature import RowCurvature
from robot_agent.row_visibility import CanopySigmaReference, unseen_rows
from robot_agent.run_log import RunLog
from robot_agent.safety import Safety, SafetyConfig, output_problem

CRUISE_SPEED_MPS = 0.6  # the slowest speed of the paper's speed study (0.6, 1.0, 1.4 m/s)
CONTROL_HZ = 20.0  # DESIGN.md: control at 20 Hz
PID_HZ = 100.0  # the gyro's rate
PERCEPTION_LATENCY_S = 0.03  # lock-step: capture → result (`cropfollow bench perception`: INT8 p50 7.4 ms, p95 11.4 ms; plus frame transfer and margin)
EFFECTIVE_TRACK_M = 0.39  # skid-steer effective track of TerraSentia (1.5 × 0.26 m geometric)
ROW_NOT_SEEN = "row_not_seen"  # the outcome of a result not fused because a row was not seen
# ... and of one not fused because, under a closed canopy, its σ of d was over the fixed floor
# but under the row's own level's bar: not evidence either way (CanopySigmaReference)
ROW_UNSURE = "row_unsure"
ROW_ALONE = "row_alone"  # the outcome tag of a result fused from one row (see _fuse)
# A result from one row is less sure than from two. On the one-row calibration's frames
# (tests/robot_agent/test_one_row_calibration.py, docs/perception.md "Following one row") the
# candidate sim-0.3's mean L1 with one row missing was 0.9-1.5x its φ L1 and 1.0-1.8x its d
# L1 with both rows there (sim-0.2's, which is not trusted: 1.5-3.2x and 1.3-2.2x). Its σ is
# scaled up by these before it is fused: a design choice at the top of sim-0.3's range in d
# and over it in φ, whose error steers the robot towards the gap.
ONE_ROW_SIGMA_SCALE_HEADING = 2.5
ONE_ROW_SIGMA_SCALE_RATIO = 1.5
# ... and it must agree with the estimate this well: a few times sim-0.3's one-row mean
# errors there (0.02-0.04 in d, 1.5-2.6° in φ), far under what a result is off by that puts
# the seen row on the next row beyond a gap (d off by a lane width's share, φ by many degrees)
ONE_ROW_GATE_RATIO = 0.1
ONE_ROW_GATE_DEG = 5.0


def _scaled(sigma: float | None, scale: float) -> float | None:
    return None if sigma is None else sigma * scale


class FramePerceiver(Protocol):
    def __call__(self, frame: CameraFrame) -> Observation | None: ...


def model_perceiver(perception: object) -> FramePerceiver:
    """Wrap ``robot_agent.perception.Perception`` (the shipped ONNX model)."""

    def run(frame: CameraFrame) -> Observation:
        return perception.predict(frame).observation()  # type: ignore[attr-defined, no-any-return]

    return run


def _scan_digest(scan: LidarScan) -> bytes:
    """Identical digests mean a frozen driver; a scan with no returns at all (nothing in the
    scan plane) is a live sensor seeing nothing, so it hashes its stamp instead."""
    finite = np.isfinite(scan.ranges_m)
    if not finite.any():
        return np.float64(scan.stamp_s).tobytes()
    return hashlib.blake2b(scan.ranges_m[finite].tobytes(), digest_size=8).digest()


@dataclass(frozen=True)
class AgentConfig:
    system: System = "cropfollow"  # "cropfollow" (camera model) or "lidar"
    use_imu: bool = True
    cruise_speed_mps: float = CRUISE_SPEED_MPS
    control_hz: float = CONTROL_HZ
    pid_hz: float = PID_HZ
    perception_latency_s: float = PERCEPTION_LATENCY_S
    lane_width_m: float = LANE_WIDTH_M
    effective_track_m: float = EFFECTIVE_TRACK_M
    lidar_forward_m: float = LIDAR_FORWARD_M
    mpc_backend: str = "dense"  # robot_agent.box_qp: exact, no solver interface per step
    log_frame_every: int = 20  # keep one frame in this many in the run log
    # the reference bends with the row's curvature from successive results. Off on the robot:
    # the network's φ on a bend already leans into it (the image shows the rows ahead
    # turning), and a bent reference on top cut the corners of a 9 m S-curve by 13.5 cm where
    # the paper's straight line cut 4.0 cm (docs/control.md). On for a φ that is the
    # heading to the row's tangent at the robot (the simulator's error model and oracle).
    follow_curvature: bool = False
    # With the canopy open, a result that sees one row and not the other, from a network
    # trusted with one row (Observation.one_row), is fused (its σ scaled by
    # ONE_ROW_SIGMA_SCALE_*): the robot follows the row that is there where it would
    # otherwise coast on odometry and ask after 2 m.
    fuse_one_row: bool = True

    def __post_init__(self) -> None:
        if self.system not in ("cropfollow", "lidar"):
            raise ValueError(f"system must be cropfollow or lidar, got {self.system!r}")
        if self.cruise_speed_mps <= 0 or self.control_hz <= 0 or self.pid_hz <= 0:
            raise ValueError("cruise speed, control and PID rates must be positive")


@dataclass
class Hardware:
    camera: Camera
    imu: Imu
    odometry: Odometry
    drive: Drive
    clock: Clock
    lidar: Lidar | None = None


@dataclass
class Agent:
    hardware: Hardware
    perceiver: FramePerceiver | None = None  # required for the cropfollow system
    config: AgentConfig = field(default_factory=AgentConfig)
    log: RunLog | None = None
    # the estimate and what a rewind needs (robot_agent.estimate_track)
    track: EstimateTrack = field(init=False)
    safety: Safety = field(init=False)
    mpc: Mpc = field(init=False)
    pid: YawRatePid = field(init=False)
    control_ms: list[float] = field(init=False, default_factory=list)
    # capture → the first motor command computed with that frame's result, per fused frame
    command_latency_ms: list[float] = field(init=False, default_factory=list)
    updates: list[UpdateResult] = field(init=False, default_factory=list)
    # while True (a fleet pause), the PID holds the drive stopped; the estimate runs on
    held: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        cfg = self.config
        if cfg.system == "cropfollow" and self.perceiver is None:
            raise ValueError("the cropfollow system needs a perceiver (the model or a noise model)")
        if cfg.system == "lidar" and self.hardware.lidar is None:
            raise ValueError("the lidar system needs hardware.lidar")
        now = self.hardware.clock.now()
        self.track = EstimateTrack(EstimatorConfig(lane_width_m=cfg.lane_width_m), now)
        sensor = "LiDAR" if cfg.system == "lidar" else "camera"
        self.safety = Safety(SafetyConfig(use_imu=cfg.use_imu, sensor_name=sensor), start_s=now)
        self.mpc = Mpc(MpcConfig(), backend=cfg.mpc_backend)
        self.pid = YawRatePid()
        self.curvature = RowCurvature()
        # the view of the last result that said (open, or a closed canopy): see _rewind
        self._canopy_closed: bool | None = None
        # this row's own σ level under a closed canopy (a weedy field's is higher): see _fuse;
        # kept through an operator's reset, which leaves the robot in the same field
        self.canopy_sigma = CanopySigmaReference()
        self._coast_on = False  # a row is lost and nothing is being fused (see _fuse)
        self._one_row_trusted = False  # the last result's network is trusted from one row
        self._pending: deque[tuple[float, Observation | None]] = deque()
        self._next_control_s = now
        self._last_predict_s = now
        self._last_pid_s = now
        self._yaw_ref = 0.0
        self._rho = 0.0
        self._speed_cmd = 0.0
        self._frames = 0
        self._logged_events = 0
        self._fused_stamps: list[float] = []  # fused, not yet seen by a control step
        self._controlled_stamps: list[float] = []  # seen by a control step, not yet commanded
        self._lock = threading.Lock()
        self.last_record: ControlRecord | None = None
        self._placed = False  # an operator has put the robot in the lane centre (reset)
        self.rewinds = 0
        # per rewind, whether the coast started from the row memory's lane line (False: too
        # few fused results before the loss, so from the rewound estimate's own heading)
        self.coast_from_line: list[bool] = []

    @property
    def estimator(self) -> Estimator:
        return self.track.estimator

    @property
    def frames_perceived(self) -> int:
        """Camera frames given to perception so far."""
        return self._frames

    # ---- sensor reading ------------------------------------------------------------------
    def _yaw_rate(self) -> tuple[float, float | None]:
        """(speed from the encoders, yaw rate from the gyro or the encoders)."""
        odo = self.hardware.odometry.read()
        imu = self.hardware.imu.read()
        if odo is not None:
            self.safety.observe_odometry(odo.stamp_s, odo.speed_mps)
        if imu is not None:
            self.safety.observe_imu(imu.stamp_s)
        v = 0.0 if odo is None else odo.speed_mps
        if self.config.use_imu:
            return v, None if imu is None else imu.yaw_rate_radps
        if odo is None:
            return v, None
        return v, (odo.right_wheel_mps - odo.left_wheel_mps) / self.config.effective_track_m

    def _digest(self, frame: CameraFrame) -> bytes:
        if frame.image.size == 0:  # a frame event without pixels (the simulator's noise mode)
            return frame.seq.to_bytes(8, "little", signed=True)
        return hashlib.blake2b(frame.image[::8, ::8].tobytes(), digest_size=8).digest()

    def _perceive_frame(self, frame: CameraFrame) -> Observation | None:
        assert self.perceiver is not None
        obs = self.perceiver(self._with_tilt(frame))
        if self.log is not None and self._frames % self.config.log_frame_every == 0:
            self.log.frame(frame)
        self._frames += 1
        return obs

    def _with_tilt(self, frame: CameraFrame) -> CameraFrame:
        """The frame with the body's roll and pitch from the IMU, where the agent uses one
        that measures them (a keypoint model adds them to its camera's mount)."""
        if not self.config.use_imu or frame.tilt_deg is not None:
            return frame
        imu = self.hardware.imu.read()
        if imu is None or imu.roll_deg is None or imu.pitch_deg is None:
            return frame
        return replace(frame, tilt_deg=(imu.roll_deg, imu.pitch_deg))

    def _scan_prior(self) -> RowPrior | None:
        """The estimate the LiDAR row fit searches around, once the EKF is confident."""
        st = self.estimator.state
        if st.initialised and st.covariance[0, 0] < 0.01:
            return RowPrior(st.heading_deg, st.d_left_m)
        return None

    def _perceive_scan(self, scan: LidarScan, prior: RowPrior | None) -> Observation | None:
        fit = fit_rows(scan, self.config.lane_width_m, self.config.lidar_forward_m, prior)
        if fit is None:
            return None
        return Observation(
            fit.heading_deg,
            fit.distance_ratio,
            fit.sigma_heading_deg,
            fit.sigma_ratio,
            scan.stamp_s,
            "lidar",
        )

    def _fuse(self, obs: Observation) -> None:
        values = (obs.heading_deg, obs.distance_ratio, obs.sigma_heading_deg, obs.sigma_ratio)
        problem = output_problem(*values)
        unseen = unseen_rows(obs.row_visibility)
        unsure = False
        if obs.canopy_closed and obs.row_visibility is not None:
            # perception judged σ against the fixed floor; against the row's own closed-canopy
            # level (a weedy field's is higher) a result between the two is not fused and is
            # part of a miss to safety (row_visibility.CanopySigmaReference, safety.UNSURE_MISS)
            learn = problem is None and not self.safety.blind_m()
            judged = self.canopy_sigma.judge(obs.row_visibility, obs.sigma_ratio, learn)
            unsure = bool(unseen) and not unseen_rows(judged)
        if obs.canopy_closed is not None:
            self._canopy_closed = obs.canopy_closed
        self._one_row_trusted = obs.one_row
        lost = set(self.safety.blind_m())
        one_row = self._one_row(obs, unseen, lost, problem)
        # while the robot coasts (a row lost and no row followed), a frame that happens to
        # find green where the network puts the row (the next row beyond a gap, a weed) is
        # not evidence of the row either
        coast = not one_row and (bool(unseen) or (bool(lost) and not self._may_follow(lost)))
        result = None
        given = None  # the measurement the estimator is given, for the run log
        if problem is None and coast and (self.estimator.state.initialised or self._placed):
            outcome = ROW_UNSURE if unsure else ROW_NOT_SEEN
            result = UpdateResult(outcome, math.nan)  # coast: see the module's notes
            self.updates.append(result)
        elif problem is None:
            m = Measurement(*values)
            if one_row:  # from one row: less sure than from two
                m = Measurement(
                    m.heading_deg,
                    m.distance_ratio,
                    _scaled(m.sigma_heading_deg, ONE_ROW_SIGMA_SCALE_HEADING),
                    _scaled(m.sigma_ratio, ONE_ROW_SIGMA_SCALE_RATIO),
                )
            given = m
            result = self.track.update(m, obs.stamp_s)
            self.updates.append(result)
            if result.used:
                if one_row:
                    self.updates.append(UpdateResult(ROW_ALONE, math.nan))
                self._fused_stamps.append(obs.stamp_s)
                sigma = obs.sigma_heading_deg
                self.curvature.observe(
                    math.radians(obs.heading_deg), None if sigma is None else math.radians(sigma)
                )
        fused = result is not None and result.used
        # one health record per result, with the estimator's verdict (a rejected one is unhealthy)
        self.safety.observe_perception(
            obs.stamp_s,
            *values,
            gated=result is not None and result.outcome == GATED,
            rows_unseen=None if obs.row_visibility is None else unseen,
            rows_unsure=unseen if unsure else (),
            measured=fused and self._may_follow(lost),  # following, not a stray fuse
        )
        lost = set(self.safety.blind_m())
        rewound = False
        if not lost:
            self._coast_on = False
        elif not self._coast_on and not self._may_follow(lost):
            # coasting begins (a row lost with none followed, or the followed row lost too):
            # the estimate of REWIND_S ago replayed; a second row lost in the same coast finds
            # it already coasting, with no result fused since the first to go back to
            self._coast_on = True
            self._rewind()
            rewound = True
        if self.log is not None:
            row_alone = one_row and result is not None and result.used
            self.log.perception(obs, result, problem, given, rewound=rewound, row_alone=row_alone)

    def _may_follow(self, lost: set[str]) -> bool:
        """Whether the robot may follow the row that is there: a network trusted from one row,
        one row lost (or none), the canopy open, and no coast begun (once coasting, only both
        rows found again end it)."""
        return (
            self.config.fuse_one_row
            and self._one_row_trusted
            and self._canopy_closed is False
            and len(lost) <= 1
            and not self._coast_on
        )

    def _one_row(
        self, obs: Observation, unseen: tuple[str, ...], lost: set[str], problem: str | None
    ) -> bool:
        """Whether to fuse this result from the one row it sees: it misses exactly one row
        (the lost one, if a row is lost), following is allowed, and its φ and d agree with
        the estimate within ONE_ROW_GATE_*: over a gap the network sometimes puts the seen
        row on the next row beyond it or on far plants (a scratch trace of gaps-5m seed 0),
        which the estimator's gate, with the widened σ, let through."""
        # _may_follow reads this result's trust (set by _fuse before it asks)
        if problem is not None or len(unseen) != 1 or not self._may_follow(lost):
            return False
        if obs.canopy_closed is not False or (lost and set(unseen) != lost):
            return False
        st = self.estimator.state
        if not st.initialised:
            return False
        return (
            abs(obs.distance_ratio - st.distance_ratio) <= ONE_ROW_GATE_RATIO
            and abs(obs.heading_deg - st.heading_deg) <= ONE_ROW_GATE_DEG
        )

    def _rewind(self) -> None:
        """A row was just declared lost: the estimate of ``REWIND_S`` ago with the encoder and
        gyro inputs since, restarted from the row memory's lane line where it has one
        (``EstimateTrack.rewind``)."""
        from_line = self.track.rewind()
        if from_line is None:
            return
        self.coast_from_line.append(from_line)
        # the longer coast only with the canopy open: under a closed one a gap is found from
        # σ alone, late, when the estimate has already bent towards it (late-gaps seed 2: a
        # coast from the line touched a stalk 2.1 m in; docs/perception.md)
        self.safety.coast_from_line(from_line and self._canopy_closed is False)
        self._fused_stamps = []
        self.rewinds += 1

    # ---- the control law -----------------------------------------------------------------
    def _control(self, now: float, v: float, omega: float | None) -> ControlRecord:
        t0 = time.perf_counter()
        self._controlled_stamps += self._fused_stamps
        self._fused_stamps = []
        dt = max(0.0, now - self._last_predict_s)
        self._last_predict_s = now
        u = ControlInput(v, 0.0 if omega is None else omega)
        if self.log is not None:
            self.log.input(now, u, dt, coasting=self._coast_on)
        state = self.track.predict(now, u, dt, coasting=self._coast_on)
        self.curvature.move(u.speed_mps * math.cos(state.heading_rad) * dt, u.yaw_rate_radps * dt)
        decision = self.safety.check(now)
        self._log_safety_events()
        rho = 0.0
        mpc_ms = 0.0
        if decision.may_drive and (state.initialised or self._placed):
            speed = self.config.cruise_speed_mps * decision.speed_scale
            kappa = self.curvature.curvature_per_m if self.config.follow_curvature else 0.0
            result = self.mpc.solve(ReferenceLine.from_estimate(state, kappa), self._rho)
            rho, mpc_ms = result.rho_now, result.solve_ms
            self._speed_cmd, self._yaw_ref, self._rho = speed, rho * speed, rho
        else:
            self._speed_cmd, self._yaw_ref, self._rho = 0.0, 0.0, 0.0
            self.mpc.reset()
            self.pid.reset()
        record = ControlRecord(
            now, state, decision, rho, self._yaw_ref, self._speed_cmd, mpc_ms, omega
        )
        self.control_ms.append((time.perf_counter() - t0) * 1e3)
        if self.log is not None:
            self.log.control(record)
        self.last_record = record
        return record

    def _log_safety_events(self) -> None:
        if self.log is None:
            self._logged_events = len(self.safety.events)
            return
        for ev in self.safety.events[self._logged_events :]:
            self.log.safety_event(ev.stamp_s, ev.previous, ev.state, ev.reasons)
        self._logged_events = len(self.safety.events)

    def _pid(self, now: float, omega: float | None) -> None:
        dt = max(0.0, now - self._last_pid_s)
        self._last_pid_s = now
        if self._controlled_stamps:
            self.command_latency_ms += [(now - s) * 1e3 for s in self._controlled_stamps]
            self._controlled_stamps = []
        if self._speed_cmd <= 0.0 or self.held:
            self.hardware.drive.stop()
            return
        measured = self._yaw_ref if omega is None else omega
        self.hardware.drive.command(self._speed_cmd, self.pid.step(self._yaw_ref, measured, dt))

    # ---- the scheduling core, shared by both clocks ---------------------------------------
    def _read_capture(self) -> CameraFrame | LidarScan | None:
        """The primary sensor's newest capture (the scanner for the LiDAR system, else the
        camera). Touches no agent state: real time calls it outside the lock, since a real
        camera's read blocks until the next frame."""
        hw = self.hardware
        if self.config.system == "lidar":
            return None if hw.lidar is None else hw.lidar.read()
        return hw.camera.read()

    def _observe_capture(self, capture: CameraFrame | LidarScan) -> RowPrior | None:
        """Tell safety the primary sensor is alive, with a digest that shows a frozen driver;
        for a scan, return the row fit's prior (read here, under the lock in real time)."""
        if isinstance(capture, LidarScan):
            self.safety.observe_frame(capture.stamp_s, _scan_digest(capture))
            return self._scan_prior()
        self.safety.observe_frame(capture.stamp_s, self._digest(capture))
        return None

    def _perceive(
        self, capture: CameraFrame | LidarScan, prior: RowPrior | None
    ) -> Observation | None:
        """Perception on one capture; touches no estimator state (real time runs it outside
        the lock)."""
        if isinstance(capture, LidarScan):
            return self._perceive_scan(capture, prior)
        return self._perceive_frame(capture)

    def _control_slot(self, now: float) -> None:
        """Read the gyro and encoders, run a control step when one is due (or a result was
        just fused), then the yaw-rate PID."""
        v, omega = self._yaw_rate()
        period_s = 1.0 / self.config.control_hz
        if self._fused_stamps:
            # a fresh result is acted on at once, and the next slot is a period after it: a
            # slot just after a result would only re-solve on the same estimate moved a few
            # centimetres (with the camera at the control rate, that was every second solve)
            self._control(now, v, omega)
            self._next_control_s = now + period_s
        elif now + 1e-9 >= self._next_control_s:
            # a late slot (real time) is not caught up with a burst of steps
            self._next_control_s = max(self._next_control_s + period_s, now)
            self._control(now, v, omega)
        self._pid(now, omega)

    # ---- lock-step ------------------------------------------------------------------------
    def tick(self) -> None:
        """One simulator step: read what arrived, release due perception, control, PID."""
        now = self.hardware.clock.now()
        capture = self._read_capture()
        if capture is not None:
            prior = self._observe_capture(capture)
            if not self._pending:  # one inference at a time
                due_s = capture.stamp_s + self.config.perception_latency_s
                self._pending.append((due_s, self._perceive(capture, prior)))
        while self._pending and self._pending[0][0] <= now + 1e-9:
            _, obs = self._pending.popleft()
            if obs is not None:
                self._fuse(obs)
        self._control_slot(now)

    def estop(self, reason: str = "e-stop") -> None:
        with self._lock:  # real time: called from the fleet's thread
            self.safety.estop(self.hardware.clock.now(), reason)
            self._speed_cmd = 0.0
            self.hardware.drive.stop()

    def reset_safety(self, reason: str = "operator reset") -> None:
        """What a person does after an intervention: clear the latches, forget the estimate."""
        with self._lock:
            now = self.hardware.clock.now()
            self.safety.reset(now)
            self._log_safety_events()
            if self.log is not None:
                self.log.safety_event(now, self.safety.state, "reset", (reason,))
            self.track.reset(now)
            self._last_predict_s = now
            self._pending.clear()
            self._coast_on = False
            self._placed = True  # the estimator's prior: the lane centre, along the row
            self.curvature.reset()  # moved by a person: the row's bend is measured anew
            self.mpc.reset()
            self.pid.reset()

    # ---- real time ------------------------------------------------------------------------
    def run_realtime(self, duration_s: float, stop: threading.Event | None = None) -> None:
        """Perception thread at camera rate, control thread on the clock; returns after
        ``duration_s`` or when ``stop`` is set. Stops the drive on the way out."""
        stop = stop or threading.Event()
        hw, cfg = self.hardware, self.config
        end = hw.clock.now() + duration_s
        errors: list[BaseException] = []

        def perception_loop() -> None:
            try:
                while not stop.is_set():
                    capture = self._read_capture()  # outside the lock: it may block
                    if capture is None:
                        time.sleep(0.002)
                        continue
                    with self._lock:
                        prior = self._observe_capture(capture)
                    obs = self._perceive(capture, prior)  # outside the lock: the slow part
                    if obs is not None:
                        with self._lock:
                            self._fuse(obs)
            except BaseException as exc:  # surfaced by the caller
                errors.append(exc)
                stop.set()

        worker = threading.Thread(target=perception_loop, name="perception", daemon=True)
        worker.start()
        period = 1.0 / cfg.pid_hz
        try:
            while not stop.is_set() and hw.clock.now() < end:
                now = hw.clock.now()
                with self._lock:
                    self._control_slot(now)
                time.sleep(max(0.0, period - (hw.clock.now() - now)))
        finally:
            stop.set()
            worker.join(timeout=2.0)
            hw.drive.stop()
        if errors:
            raise errors[0]
