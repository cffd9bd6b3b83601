"""A real robot's config: one TOML file (``cropfollow agent run --config robot.toml``).

Every key is documented in docs/robot.md; a file with an unknown key, a missing one or a
value out of range is refused with a message that names the key and says what it takes.
Relative paths are relative to the config file. Example::

    [robot]
    name = "terra-07"
    log_dir = "runs"                  # one MCAP run log per run

    [model]
    package = "models/cropfollow-perception-sim-0.4.cfpkg"
    trusted_keys = ["models/cropfollow-dev.pub"]
    updater_dir = "models-ota"        # optional: take over-the-air deploys (needs [fleet])

    [camera]
    adapter = "opencv"
    source = 0                        # /dev/video0; or "rtsp://…", or a video file
    calibration = "camera.json"       # optional: intrinsics (cropfollow camera JSON)
    mount_pitch_deg = 10.0            # optional: the mount, needed by keypoint models

    [drive]
    adapter = "dry-run"               # or your driver, "package.module:make"

    [limits]
    cruise_speed_mps = 0.6

    [fleet]                           # optional: without it the robot drives one run alone
    server = "https://fleet.example"
    robot_id = 7
    key_file = "robot.key"
    outbox = "outbox.db"
    ca_file = "farm-ca.pem"           # the farm's CA: the server's certificate is checked

    [clips]                           # optional: keep clips around interventions (docs/robot.md)
    folder = "clips"
    quota_mib = 1024                  # the clips' disk quota; the oldest uploaded go first
"""

from __future__ import annotations

import difflib
import ssl
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from cropfollow.camera import Camera as CameraIntrinsics
from cropfollow.camera import CameraError
from cropfollow.keypoints import CameraGeometry
from robot_agent.agent import CONTROL_HZ, CRUISE_SPEED_MPS, PID_HZ
from robot_agent.clips.store import DEFAULT_QUOTA_BYTES
from robot_agent.estimator import LANE_WIDTH_M

MAX_SPEED_MPS = 1.6  # the TerraSentia-class drive's top speed (sim/robot.py MAX_SPEED_MPS)


class RobotConfigError(ValueError):
    """A config that cannot be used; the message names the file and the key."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RobotSection(_Section):
    name: str = Field(min_length=1, max_length=100, description="the robot's name in run logs")
    log_dir: Path = Field(Path("runs"), description="where run logs are written")


class ModelSection(_Section):
    package: Path = Field(description="the model package (.cfpkg) to run")
    trusted_keys: list[Path] = Field(
        min_length=1, description="public keys (.pub) it must be signed by"
    )
    threads: int = Field(2, ge=1, le=16, description="onnxruntime intra-op threads")
    updater_dir: Path | None = Field(
        None,
        description="where the model updater keeps its versions and journal; with [fleet], "
        "the robot takes over-the-air deploys from the server's rollouts (docs/ota.md); "
        "without it a deploy is refused",
    )


class AdapterSection(BaseModel):
    """``adapter`` names the implementation; the table's other keys are its options."""

    model_config = ConfigDict(extra="allow")
    adapter: str = Field(min_length=1)

    def options(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class CameraSection(AdapterSection):
    calibration: Path | None = Field(None, description="intrinsics JSON (cropfollow camera format)")
    # the mount, for keypoint-family models (docs/perception.md): φ and d come from the
    # network's keypoints with the calibration and the camera's attitude on level ground
    mount_roll_deg: float | None = Field(
        None, ge=-45, le=45, description="camera roll on level ground, right side down positive"
    )
    mount_pitch_deg: float | None = Field(
        None, ge=-45, le=45, description="camera pitch on level ground, down positive"
    )


class LimitsSection(_Section):
    cruise_speed_mps: float = Field(CRUISE_SPEED_MPS, gt=0, le=MAX_SPEED_MPS)
    lane_width_m: float = Field(LANE_WIDTH_M, ge=0.3, le=1.5)
    control_hz: float = Field(CONTROL_HZ, ge=5, le=100)
    pid_hz: float = Field(PID_HZ, ge=10, le=1000)
    log_frame_every: int = Field(20, ge=1, description="keep one frame in this many in the log")


class ClipsSection(_Section):
    enabled: bool = Field(True, description="keep clips; false turns them off, the folder kept")
    folder: Path = Field(Path("clips"), description="where clips and their index are kept")
    quota_mib: float = Field(
        DEFAULT_QUOTA_BYTES / 2**20,
        gt=0,
        le=2**30,
        description="the clips' disk quota in MiB (2^20 bytes); the oldest uploaded are "
        "evicted first, then the oldest unrequested (reported)",
    )

    @property
    def quota_bytes(self) -> int:
        return max(1, int(self.quota_mib * 2**20))


class FleetSection(_Section):
    server: str = Field(description="the fleet server's URL, http(s)://host:port")
    robot_id: int = Field(ge=1)
    key_file: Path = Field(
        description="a file holding the key `cropfollow server add-robot` printed"
    )
    outbox: Path = Field(Path("outbox.db"), description="the durable outbox (SQLite)")
    ca_file: Path | None = Field(
        None,
        description="the CA certificate (PEM) the server's TLS certificate must chain to; "
        "without it an https:// server is checked against the system's CAs",
    )

    @field_validator("server")
    @classmethod
    def _http(cls, v: str) -> str:
        if not v.startswith(("http://", "https://")):
            raise ValueError("must start with http:// or https://")
        return v.rstrip("/")


class RobotConfig(_Section):
    robot: RobotSection
    model: ModelSection
    camera: CameraSection
    drive: AdapterSection
    imu: AdapterSection = AdapterSection(adapter="none")
    odometry: AdapterSection = AdapterSection(adapter="none")
    limits: LimitsSection = LimitsSection()
    fleet: FleetSection | None = None
    clips: ClipsSection | None = None
    path: Path = Field(Path("robot.toml"), exclude=True)

    @property
    def config_dir(self) -> Path:
        return self.path.parent

    def resolve(self, p: Path) -> Path:
        return p if p.is_absolute() else self.config_dir / p

    def intrinsics(self) -> CameraIntrinsics | None:
        return None if self.camera.calibration is None else _intrinsics(self)

    def geometry(self) -> CameraGeometry | None:
        """The camera's calibration and mount for keypoint models; None unless [camera] has
        a calibration and mount_pitch_deg (roll defaults to 0)."""
        if self.camera.calibration is None or self.camera.mount_pitch_deg is None:
            return None
        return CameraGeometry(
            _intrinsics(self), self.camera.mount_roll_deg or 0.0, self.camera.mount_pitch_deg
        )

    def fleet_tls(self) -> ssl.SSLContext | None:
        """The TLS context of the fleet link: for an https:// server, one that verifies the
        server's certificate (against ``ca_file`` alone when given, else the system's CAs)
        and its host name; None for plain http://."""
        assert self.fleet is not None
        if not self.fleet.server.startswith("https://"):
            return None
        ca = None if self.fleet.ca_file is None else self.resolve(self.fleet.ca_file)
        try:
            return ssl.create_default_context(cafile=ca)
        except (OSError, ssl.SSLError) as exc:
            raise RobotConfigError(
                f"{self.path}: [fleet] ca_file = {str(self.fleet.ca_file)!r}: not a readable PEM "
                f"CA certificate ({exc}); copy the farm CA's certificate (not its key) there"
            ) from None

    def fleet_key(self) -> str:
        assert self.fleet is not None
        path = self.resolve(self.fleet.key_file)
        try:
            key = path.read_text().strip()
        except OSError as exc:
            raise RobotConfigError(
                f"{self.path}: [fleet] key_file = {str(self.fleet.key_file)!r}: cannot read it "
                f"({exc.strerror}); put the robot's key (from `cropfollow server add-robot`) there"
            ) from exc
        if not key:
            raise RobotConfigError(f"{self.path}: [fleet] key_file {path} is empty")
        return key


def _intrinsics(cfg: RobotConfig) -> CameraIntrinsics:
    assert cfg.camera.calibration is not None
    try:
        return CameraIntrinsics.load(cfg.resolve(cfg.camera.calibration))
    except (CameraError, OSError, ValueError) as exc:
        raise RobotConfigError(f"{cfg.path}: [camera] calibration: {exc}") from exc


_SECTIONS = {name: f.annotation for name, f in RobotConfig.model_fields.items() if name != "path"}


def _where(loc: tuple[Any, ...]) -> str:
    parts = [str(p) for p in loc]
    if not parts:
        return "the file"
    if len(parts) == 1:
        return f"[{parts[0]}]"
    return f"[{parts[0]}] {'.'.join(parts[1:])}"


def _hint(loc: tuple[Any, ...]) -> str:
    """For an unknown key, the known keys it is closest to."""
    if len(loc) == 1:
        known = list(_SECTIONS)
    elif len(loc) == 2 and loc[0] in RobotConfig.model_fields:
        fields = {
            "robot": RobotSection,
            "model": ModelSection,
            "limits": LimitsSection,
            "fleet": FleetSection,
            "camera": CameraSection,
            "clips": ClipsSection,
        }.get(str(loc[0]))
        known = list(fields.model_fields) if fields else []
    else:
        return ""
    close = difflib.get_close_matches(str(loc[-1]), known, n=1)
    return (
        f" (did you mean {close[0]!r}? known: {', '.join(known)})"
        if close
        else (f" (known: {', '.join(known)})" if known else "")
    )


def load_robot_config(path: Path) -> RobotConfig:
    """Read and validate a robot's config; every problem is reported with its key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise RobotConfigError(f"{path}: cannot read the robot config ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise RobotConfigError(f"{path} is not valid TOML: {exc}") from exc
    try:
        cfg = RobotConfig.model_validate({**data, "path": path})
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = err["loc"]
            if err["type"] == "extra_forbidden":
                lines.append(f"{_where(loc)}: unknown key{_hint(loc)}")
            elif err["type"] == "missing":
                lines.append(f"{_where(loc)}: required, missing (docs/robot.md lists every key)")
            else:
                lines.append(f"{_where(loc)}: {err['msg']} (got {err.get('input')!r})")
        raise RobotConfigError(f"{path}:\n  " + "\n  ".join(lines)) from None
    for p, key in [(cfg.model.package, "[model] package")] + [
        (k, "[model] trusted_keys") for k in cfg.model.trusted_keys
    ]:
        if not cfg.resolve(p).is_file():
            raise RobotConfigError(f"{path}: {key} = {str(p)!r}: no such file ({cfg.resolve(p)})")
    if cfg.camera.calibration is not None:
        _intrinsics(cfg)
    if cfg.fleet is not None and cfg.fleet.ca_file is not None:
        if not cfg.fleet.server.startswith("https://"):
            raise RobotConfigError(
                f"{path}: [fleet] ca_file is set but server = {cfg.fleet.server!r} is plain "
                "http://: use the server's https:// URL (docs/security.md), or drop ca_file"
            )
        cfg.fleet_tls()  # a missing or unreadable CA file is reported now, not at connect
    return cfg
