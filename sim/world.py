"""The simulated world in lock-step: field, body, sensors, interventions, and the hardware ports.

``SimWorld.step()`` advances physics by one tick (``physics_hz``). Sensors sample on their own
clocks (camera at the scenario's fps, LiDAR at 40 Hz, gyro and encoders every tick) and
stamp each sample with the time its data was measured. The ports ``camera``, ``imu``,
``odometry``, ``lidar``, ``drive`` and ``clock`` implement ``robot_agent.hardware``'s
Protocols, so the agent drives the simulator exactly as it drives a robot.

An intervention is what a person walking behind would have had to do: the body touched a
stalk, or its centre left the lane (crossed a row line, e.g. through a gap). It is recorded
with time, distance along the row and cause, and the robot is put back at the lane centre,
aligned with the row, standing still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from cropfollow.camera import Camera, CameraPose
from cropfollow.messages import InterventionCause
from cropfollow.rows import Annotation, annotation_from_pose
from robot_agent.estimator import wrap
from robot_agent.hardware import CameraFrame, ImuSample, LidarScan, OdometrySample
from robot_agent.lidar_rows import LIDAR_FORWARD_M
from sim.field import Field, generate_field
from sim.passability import Passability, lane_passability
from sim.render import CameraWorldPose, FrameEffects, Renderer
from sim.robot import BodyState, SkidSteer
from sim.scenario import Scenario
from sim.sensors import (
    LIDAR_FOV_RAD,
    LIDAR_RANGE_M,
    LIDAR_RATE_HZ,
    LIDAR_STEP_RAD,
    CameraEffects,
    Encoders,
    Gyro,
    Inclinometer,
    lidar_obstacles,
    lidar_scan,
)

PHYSICS_HZ = 100.0
START_S_M = 0.5  # where a run starts, along the row
END_MARGIN_M = 1.0  # a run ends this far before the row's end
CONTACT_WINDOW_M = 0.6  # stalks this far along the row from the body are checked for contact
# One check's clearance bound covers the body while it stays this far along the row from where
# it was computed (the bound's stalks are those within CONTACT_WINDOW_M + this of it).
CONTACT_BOUND_REACH_M = 0.3
CONTACT_BOUND_SLACK_M = 1e-9  # rounding margin: a bound this close to touching is rechecked

NO_PIXELS = np.zeros((0, 0, 3), np.uint8)  # a frame event's image when frames are not rendered
STALK_CONTACT: InterventionCause = "stalk_contact"
LANE_DEPARTURE: InterventionCause = "lane_departure"


@dataclass(frozen=True)
class Intervention:
    t_s: float
    s_m: float  # distance along the row where it happened
    cause: InterventionCause  # STALK_CONTACT or LANE_DEPARTURE
    x_m: float
    y_m: float
    # a stalk contact at a lane obstacle no line of this body's width passes
    # (sim.passability): a person had to clear it whatever the robot did
    blocked: bool = False


@dataclass(frozen=True)
class _ContactBound:
    """Where the body was at the last stalk-contact check, and its clearance then."""

    s_m: float
    x_m: float
    y_m: float
    yaw_rad: float
    clearance_m: float  # min over the window's stalks of the footprint gap g (see _clearance)
    reach_m: float  # the farthest of those stalks from the body's centre


@dataclass(frozen=True)
class FrameTruth:
    """Where the camera really is relative to the lane, and what an annotator would draw."""

    s_m: float
    lateral_m: float  # left of the lane centre line, m
    heading_deg: float
    distance_ratio: float
    d_left_m: float
    d_right_m: float
    roll_deg: float
    pitch_deg: float
    height_m: float
    annotation: Annotation | None  # None when a row is out of view or the camera left the lane


class SimWorld:
    def __init__(
        self,
        scenario: Scenario,
        camera: Camera | None = None,
        *,
        field: Field | None = None,
        physics_hz: float = PHYSICS_HZ,
        start_s_m: float = START_S_M,
        interventions: bool = True,
        render_frames: bool = True,
        lidar: bool = False,
        frame_events: bool = False,
    ) -> None:
        self.scenario = scenario
        self.camera_model = camera or Camera.default()
        self.field = field or generate_field(scenario)
        self.dt_s = 1.0 / physics_hz
        self.check_interventions = interventions
        self.render_frames = render_frames
        # frames without pixels at the camera's rate: for perception error models that need
        # the capture times but not the images (fast closed-loop runs)
        self.frame_events = frame_events and not render_frames
        self.lidar_enabled = lidar
        self.renderer = Renderer(self.field, self.camera_model) if render_frames else None
        x, y, h = self.field.centre.at(start_s_m)
        self.body = SkidSteer(
            BodyState(float(x), float(y), float(h)),
            yaw_slip=scenario.robot.yaw_slip,
            speed_slip=scenario.robot.speed_slip,
            track_m=scenario.robot.track_m,
            body_width_m=scenario.robot.body_width_m,
            body_length_m=scenario.robot.body_length_m,
            rng=np.random.default_rng([scenario.seed, 2]),
            side_slope_rad=math.radians(scenario.ground.side_slope_deg),
        )
        # obstacles in a lane (tall weeds, lodged stalks) a person has moved out of the way
        ids = self.field.stalk_obstacle_id
        self._cleared = None if ids is None else np.zeros(len(ids), bool)
        sens = scenario.sensors
        self.gyro = Gyro(
            sens.gyro_noise_radps,
            sens.gyro_bias_walk_radps,
            np.random.default_rng([scenario.seed, 3]),
        )
        self.encoders = Encoders(sens.encoder_noise_mps, np.random.default_rng([scenario.seed, 4]))
        # its own stream, so that runs recorded before it existed draw the same numbers
        self.inclinometer = Inclinometer(
            sens.attitude_noise_deg, np.random.default_rng([scenario.seed, 7])
        )
        self.effects = CameraEffects(
            scenario,
            self.camera_model.fx,
            self.camera_model.fy,
            np.random.default_rng([scenario.seed, 5]),
        )
        # the effects of the latest frame (None before the first): its leaf over the lens
        self.frame_effects: FrameEffects | None = None
        self._lidar_rng = np.random.default_rng([scenario.seed, 6])
        self._obstacles = (
            lidar_obstacles(self.field, scenario.sensors.lidar_height_m) if lidar else None
        )
        self._s_m = start_s_m  # the body's arc length: also the hint for locating it
        self._contact_bound: _ContactBound | None = None
        self._lane_pose: tuple[float, float, float] | None = None  # lane_position's pose
        self._lane = (0.0, 0.0, 0.0)
        self.t_s = 0.0
        self.interventions: list[Intervention] = []
        self.distance_m = 0.0  # driven along the row (progress in s)
        self._frame_seq = 0
        self._next_frame_s = 0.0
        self._next_scan_s = 0.0
        self._last_pitch = self._terrain()[1]
        self._last_frame_s = 0.0
        self._frame: CameraFrame | None = None
        self._frame_read = True
        self._imu: ImuSample | None = None
        self._attitude_deg: tuple[float, float] | None = None  # the IMU's (roll, pitch)
        self._odom: OdometrySample | None = None
        self._scan: LidarScan | None = None
        self._scan_read = True
        # Hardware ports (robot_agent.hardware Protocols).
        self.camera = _CameraPort(self)
        self.imu = _ImuPort(self)
        self.odometry = _OdometryPort(self)
        self.lidar = _LidarPort(self)
        self.drive = _DrivePort(self)
        self.clock = _ClockPort(self)
        self._sample_sensors()

    # -- geometry -------------------------------------------------------------------------

    def lane_position(self) -> tuple[float, float, float]:
        """(s, lateral offset e, heading error) of the body centre. Kept for the pose it was
        found at: the step, the terrain under a frame and the run's trace all ask it of
        the same pose."""
        st = self.body.state
        pose = (st.x_m, st.y_m, st.yaw_rad)
        if pose != self._lane_pose:
            s, e, tangent = self.field.centre.locate(st.x_m, st.y_m, self._s_m)
            self._lane_pose, self._lane = pose, (s, e, wrap(st.yaw_rad - tangent))
        return self._lane

    def _terrain(self) -> tuple[float, float]:
        s, e, _ = self.lane_position()
        return self.field.terrain.attitude(s, e)

    def camera_pose(self) -> CameraWorldPose:
        st = self.body.state
        roll, pitch = self._terrain()
        f = self.scenario.camera.forward_m
        return CameraWorldPose(
            x_m=st.x_m + f * math.cos(st.yaw_rad),
            y_m=st.y_m + f * math.sin(st.yaw_rad),
            z_m=self.scenario.camera.height_m,
            yaw_rad=st.yaw_rad,
            pitch_rad=math.radians(self.scenario.camera.pitch_deg) + pitch,
            roll_rad=roll,
        )

    def truth(self, pose: CameraWorldPose | None = None, annotation: bool = True) -> FrameTruth:
        """The ground truth of the camera at ``pose`` (default: now); ``annotation=False``
        skips projecting the synthetic row annotation (the costly part)."""
        # the camera is a few decimetres ahead of the body: the body's s is a close hint
        hint = None if pose is not None else self._s_m
        p = pose or self.camera_pose()
        s, e, tangent = self.field.centre.locate(p.x_m, p.y_m, hint)
        d_left, d_right = self.field.lane_distances(s, e)
        heading = wrap(p.yaw_rad - tangent)
        width = d_left + d_right
        ratio = d_left / width
        ann = None
        if annotation and 0.0 < ratio < 1.0:
            cam_pose = CameraPose(
                p.z_m, math.degrees(p.roll_rad), math.degrees(p.pitch_rad), math.degrees(heading)
            )
            try:
                ann = annotation_from_pose(
                    self.camera_model,
                    cam_pose,
                    width,
                    ratio,
                    horizon_visible=not self.scenario.canopy_closed,
                )
            except ValueError:
                ann = None
        return FrameTruth(
            s_m=s,
            lateral_m=e,
            heading_deg=math.degrees(heading),
            distance_ratio=ratio,
            d_left_m=d_left,
            d_right_m=d_right,
            roll_deg=math.degrees(p.roll_rad),
            pitch_deg=math.degrees(p.pitch_rad),
            height_m=p.z_m,
            annotation=ann,
        )

    def render(self, pose: CameraWorldPose | None = None, dt_s: float | None = None):  # type: ignore[no-untyped-def]
        """Render the camera's view now (with this frame's effects)."""
        if self.renderer is None:
            self.renderer = Renderer(self.field, self.camera_model)
        p = pose or self.camera_pose()
        pitch = p.pitch_rad - math.radians(self.scenario.camera.pitch_deg)
        dt = self._frame_dt(dt_s)
        pitch_rate = (pitch - self._last_pitch) / max(dt, 1e-3)
        self._last_pitch = pitch
        return self.renderer.render(p, self._next_effects(dt, pitch_rate))

    def _frame_dt(self, dt_s: float | None) -> float:
        if dt_s is not None:
            return dt_s
        return max(self.t_s - self._last_frame_s, 1.0 / self.scenario.camera.fps)

    def _next_effects(self, dt_s: float, pitch_rate_radps: float) -> FrameEffects:
        self._last_frame_s = self.t_s
        self.frame_effects = self.effects.next(
            self.t_s, dt_s, self.body.state.true_yaw_rate_radps, pitch_rate_radps
        )
        return self.frame_effects

    # -- time -----------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self._s_m >= self.field.row_end_m - END_MARGIN_M

    def step(self) -> None:
        """Advance one physics tick."""
        dt = self.dt_s
        s_before = self._s_m
        self.body.step(dt)
        self.t_s += dt
        s, e, _ = self.lane_position()
        self._s_m = s
        self.distance_m += max(0.0, s - s_before)
        if self.check_interventions:
            self._check_intervention(s, e)
        self._sample_sensors()

    def run_for(self, seconds: float) -> None:
        for _ in range(max(1, round(seconds / self.dt_s))):
            self.step()

    def _check_intervention(self, s: float, e: float) -> None:
        f = self.field
        cause: InterventionCause | None = None
        if self._stalk_contact(s):
            cause = STALK_CONTACT
        elif e > f.row_offset_at(f.left_row, s) or e < f.row_offset_at(f.right_row, s):
            cause = LANE_DEPARTURE
        if cause is None:
            return
        st = self.body.state
        touched = self._clear_obstacles(s) if cause == STALK_CONTACT else set()
        blocked = bool(touched) and bool(touched & self.blocking_obstacles)
        self.interventions.append(Intervention(self.t_s, s, cause, st.x_m, st.y_m, blocked))
        self.place_in_lane(s)

    def _stalk_contact(self, s: float) -> bool:
        """``_stalk_contact_exact``, skipped while the last clearance bound proves it False:
        the body has not moved or turned enough since to reach any stalk that check's window
        could hold."""
        b = self._contact_bound
        if b is not None and abs(s - b.s_m) <= CONTACT_BOUND_REACH_M:
            st = self.body.state
            moved = math.hypot(st.x_m - b.x_m, st.y_m - b.y_m)
            turned = abs(wrap(st.yaw_rad - b.yaw_rad))
            if b.clearance_m - moved - turned * b.reach_m > CONTACT_BOUND_SLACK_M:
                return False
        if self._stalk_contact_exact(s):
            self._contact_bound = None
            return True
        self._contact_bound = self._clearance(s)
        return False

    def _stalk_contact_exact(self, s: float) -> bool:
        """Does the body's footprint hold a stalk within CONTACT_WINDOW_M of s along the row?"""
        f = self.field
        lo, hi = np.searchsorted(f.stalk_s, [s - CONTACT_WINDOW_M, s + CONTACT_WINDOW_M])
        if hi <= lo:
            return False
        inside = self.body.footprint_contains(f.stalk_xy[lo:hi], f.stalk_radius_m[lo:hi])
        if self._cleared is None:
            return bool(np.any(inside))
        inside &= ~self._cleared[lo:hi]
        return bool(np.any(inside))

    def _clear_obstacles(self, s: float) -> set[int]:
        """What the person does at a stalk contact besides putting the robot back: moves the
        lane obstacles it touched (a tall weed pulled, a lodged stalk lifted aside) out of
        the way, every circle of each; a row's own plants stay. Returns their ids."""
        f = self.field
        if self._cleared is None or f.stalk_obstacle_id is None:
            return set()
        lo, hi = np.searchsorted(f.stalk_s, [s - CONTACT_WINDOW_M, s + CONTACT_WINDOW_M])
        inside = self.body.footprint_contains(f.stalk_xy[lo:hi], f.stalk_radius_m[lo:hi])
        touched = f.stalk_obstacle_id[lo:hi][inside & ~self._cleared[lo:hi]]
        touched = touched[touched >= 0]
        if len(touched):
            self._cleared |= np.isin(f.stalk_obstacle_id, touched)
        return {int(i) for i in touched}

    @cached_property
    def passability(self) -> Passability:
        """The robot's lane obstacles over the whole row and whether its body can pass each
        (computed when first asked: at a stalk contact in a field with lane obstacles, or
        for a run's report)."""
        r = self.scenario.robot
        return lane_passability(self.field, r.body_width_m, r.body_length_m)

    @cached_property
    def blocking_obstacles(self) -> frozenset[int]:
        """Ids of the lane obstacles that no line of this body passes."""
        if self.field.stalk_obstacle_id is None:
            return frozenset()
        return frozenset(o.obstacle_id for o in self.passability.obstacles if not o.passable)

    def _clearance(self, s: float) -> _ContactBound:
        """The body's clearance now to every stalk within CONTACT_WINDOW_M +
        CONTACT_BOUND_REACH_M of s. A stalk is in the footprint when g = max(|f| − (L/2 + r),
        |l| − (W/2 + r)) ≤ 0, (f, l) its body-frame position; g is 1-Lipschitz in (f, l),
        which moves by at most |Δc| + |Δψ|·|q − c| when the body's centre c moves by Δc and
        it turns by Δψ — so no such stalk is reached while min g > |Δc| + |Δψ|·max |q − c|."""
        f, body = self.field, self.body
        st = body.state
        reach = CONTACT_WINDOW_M + CONTACT_BOUND_REACH_M
        lo, hi = np.searchsorted(f.stalk_s, [s - reach, s + reach])
        if hi == lo:
            return _ContactBound(s, st.x_m, st.y_m, st.yaw_rad, math.inf, 0.0)
        d = f.stalk_xy[lo:hi] - np.array([st.x_m, st.y_m])
        r = f.stalk_radius_m[lo:hi]
        c, sn = math.cos(st.yaw_rad), math.sin(st.yaw_rad)
        fwd = d[:, 0] * c + d[:, 1] * sn
        left = -d[:, 0] * sn + d[:, 1] * c
        gap = np.maximum(
            np.abs(fwd) - (0.5 * body.body_length_m + r),
            np.abs(left) - (0.5 * body.body_width_m + r),
        )
        distance = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
        return _ContactBound(s, st.x_m, st.y_m, st.yaw_rad, float(gap.min()), float(distance.max()))

    def place_body(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Put the robot down at a world pose, standing, and look up where that is along the
        row (for tools that sample poses; a run's interventions use ``place_in_lane``)."""
        self.body.place(x_m, y_m, yaw_rad)
        st = self.body.state
        self._s_m = self.field.centre.locate(st.x_m, st.y_m)[0]  # anywhere: no hint

    def place_in_lane(self, s_m: float) -> None:
        """Put the robot down in the lane centre at arc length s, along the row, standing."""
        f = self.field
        s_m = min(s_m, f.row_end_m - END_MARGIN_M)
        centre = 0.5 * (f.row_offset_at(f.left_row, s_m) + f.row_offset_at(f.right_row, s_m))
        x, y, h = f.centre.at(s_m)
        self.body.place(float(x - centre * math.sin(h)), float(y + centre * math.cos(h)), float(h))

    def _sample_sensors(self) -> None:
        st = self.body.state
        t = self.t_s
        frame_due = (self.render_frames or self.frame_events) and t + 1e-9 >= self._next_frame_s
        if frame_due:
            # the IMU's attitude is sampled at the camera's rate: only frames use it, and
            # locating the body on the terrain at the physics rate would cost the fast loop
            self._attitude_deg = self.inclinometer.measure(*self._terrain())
        roll_deg, pitch_deg = self._attitude_deg or (None, None)
        self._imu = ImuSample(
            t, self.gyro.measure(st.true_yaw_rate_radps, self.dt_s), roll_deg, pitch_deg
        )
        left, right = self.encoders.measure(*self.body.wheel_speeds_mps())
        self._odom = OdometrySample(t, left, right)
        if frame_due:
            self._next_frame_s += 1.0 / self.scenario.camera.fps
            if self.render_frames:
                image = self.render()
            else:
                # the frame's effects all the same (a leaf over the lens is a condition of
                # the error model, sim.error_conditions): the effects' own random stream
                # draws the same whatever the rates, so a run with pixels sees the same
                # leaves; the pitch rate, for blur only, is not worth the terrain lookup here
                self._next_effects(self._frame_dt(None), 0.0)
                image = NO_PIXELS
            self._frame = CameraFrame(image, t, self._frame_seq)
            self._frame_seq += 1
            self._frame_read = False
        if self.lidar_enabled and t + 1e-9 >= self._next_scan_s:
            self._next_scan_s += 1.0 / LIDAR_RATE_HZ
            self._scan = self.scan()
            self._scan_read = False

    def scan(self) -> LidarScan:
        st = self.body.state
        if self._obstacles is None:
            self._obstacles = lidar_obstacles(self.field, self.scenario.sensors.lidar_height_m)
        centres, radii = self._obstacles.near(self._s_m)
        origin = (
            st.x_m + LIDAR_FORWARD_M * math.cos(st.yaw_rad),
            st.y_m + LIDAR_FORWARD_M * math.sin(st.yaw_rad),
        )
        ranges = lidar_scan(
            origin, st.yaw_rad, centres, radii, self.scenario.sensors.lidar_noise_m, self._lidar_rng
        )
        return LidarScan(self.t_s, -0.5 * LIDAR_FOV_RAD, LIDAR_STEP_RAD, LIDAR_RANGE_M, ranges)


class _CameraPort:
    def __init__(self, world: SimWorld) -> None:
        self._w = world

    def read(self) -> CameraFrame | None:
        w = self._w
        if w._frame is None or w._frame_read:
            return None
        w._frame_read = True
        return w._frame


class _ImuPort:
    def __init__(self, world: SimWorld) -> None:
        self._w = world

    def read(self) -> ImuSample | None:
        return self._w._imu


class _OdometryPort:
    def __init__(self, world: SimWorld) -> None:
        self._w = world

    def read(self) -> OdometrySample | None:
        return self._w._odom


class _LidarPort:
    def __init__(self, world: SimWorld) -> None:
        self._w = world

    def read(self) -> LidarScan | None:
        w = self._w
        if w._scan is None or w._scan_read:
            return None
        w._scan_read = True
        return w._scan


class _DrivePort:
    def __init__(self, world: SimWorld) -> None:
        self._w = world

    def command(self, speed_mps: float, yaw_rate_radps: float) -> None:
        self._w.body.command(speed_mps, yaw_rate_radps)

    def stop(self) -> None:
        self._w.body.command(0.0, 0.0)


class _ClockPort:
    def __init__(self, world: SimWorld) -> None:
        self._w = world

    def now(self) -> float:
        return self._w.t_s


def pose_in_lane(
    field: Field, s_m: float, distance_ratio: float, heading_deg: float, roll_deg: float = 0.0
) -> CameraWorldPose:
    """The camera at arc length s, ratio d across the lane and heading φ, at its mount height."""
    sc = field.scenario
    left = float(field.row_offset(field.left_row, s_m))
    right = float(field.row_offset(field.right_row, s_m))
    e = left - distance_ratio * (left - right)
    x, y, h = field.centre.at(s_m)
    return CameraWorldPose(
        x_m=float(x - e * math.sin(h)),
        y_m=float(y + e * math.cos(h)),
        z_m=sc.camera.height_m,
        yaw_rad=float(h) + math.radians(heading_deg),
        pitch_rad=math.radians(sc.camera.pitch_deg),
        roll_rad=math.radians(roll_deg),
    )
