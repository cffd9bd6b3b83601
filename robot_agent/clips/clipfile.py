"""The clip file (``*.cfclip``, docs/flywheel.md "The clip file"): one ZIP, entries stored
(the frames are JPEG already), named and addressed by the sha256 of its bytes.

``clip.json`` comes first, then ``frames/NNNNNN.jpg`` in time order. Every entry carries the
same fixed date (1980-01-01, the ZIP epoch), so the same frames and state always make the
same bytes and the same name: a clip written twice is stored once and uploaded once.

``ClipMeta`` is clip.json's shape as the robot writes it, and what ``read_clip`` checks a
file against (a reader never trusts a file's name: it hashes the bytes).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import uuid
import zipfile
from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from cropfollow.messages import InterventionCause, SafetyState

FORMAT_VERSION = 1
CLIP_SUFFIX = ".cfclip"
CLIP_JSON = "clip.json"
FRAME_NAME = "frames/{index:06d}.jpg"
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest date a ZIP entry can carry: fixed bytes
PART_PREFIX = ".part-"  # a clip being written; a crash may leave one, ClipStore removes it

# What made the robot keep a clip (docs/flywheel.md).
ClipTrigger = Literal[
    "intervention", "help_request", "estop", "capture", "high_sigma", "shadow_disagreement"
]
CLIP_TRIGGERS: tuple[ClipTrigger, ...] = get_args(ClipTrigger)


class ClipFileError(ValueError):
    """A clip file that is not what docs/flywheel.md says; the message says what is wrong."""


class _Strict(BaseModel):
    # JSON has no NaN or infinity: a non-finite number is written as null where null is
    # allowed (``finite_or_none``) and refused where it is not
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class PerceptionRecord(_Strict):
    """What the steering model said of this frame (σ None: a model without σ heads)."""

    heading_deg: float | None
    distance_ratio: float | None
    sigma_heading_deg: float | None
    sigma_ratio: float | None


class EstimateRecord(_Strict):
    """The EKF's state at the control step after the frame's capture, and its σ."""

    heading_deg: float
    distance_ratio: float
    sigma_heading_deg: float = Field(ge=0)
    sigma_ratio: float = Field(ge=0)
    initialised: bool


class CommandRecord(_Strict):
    """What the controller commanded at that step (the MPC's yaw rate ρ·v)."""

    speed_mps: float
    yaw_rate_radps: float


class OdometryRecord(_Strict):
    distance_m: float = Field(ge=0, description="along the run, from the encoders")
    speed_mps: float


class FrameRecord(_Strict):
    index: int = Field(ge=0)
    stamp_s: float = Field(description="capture time, the robot's monotonic clock")
    image: str
    width: int = Field(ge=1)
    height: int = Field(ge=1)
    perception: PerceptionRecord | None
    estimate: EstimateRecord
    command: CommandRecord | None
    odometry: OdometryRecord
    safety: SafetyState
    model_version: str | None


class ClipTags(_Strict):
    field_id: int | None
    row: str | None
    growth_stage: Literal["early", "late"] | None
    distance_m: float = Field(ge=0, description="along the row at the trigger")
    model_version: str | None


class TriggerRecord(_Strict):
    """One trigger that this clip holds (an overlapping one is merged into the open clip)."""

    trigger: ClipTrigger
    stamp_s: float
    intervention_cause: InterventionCause | None
    distance_m: float = Field(ge=0)
    detail: str = ""


class ClipMeta(_Strict):
    format_version: Literal[1] = FORMAT_VERSION
    robot_id: int | None
    run_id: str | None
    trigger: ClipTrigger
    trigger_stamp_s: float
    intervention_cause: InterventionCause | None
    tags: ClipTags
    camera: dict[str, Any]  # cropfollow.camera.Camera.to_dict(), at the frames' size
    triggers: list[TriggerRecord] = Field(min_length=1)  # every trigger, in time order
    frames: list[FrameRecord] = Field(min_length=1)

    def without_frames(self) -> dict[str, Any]:
        """clip.json without ``frames``: the upload's ``meta`` (docs/flywheel.md, Upload)."""
        return self.model_dump(mode="json", exclude={"frames"})


def finite_or_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=ZIP_EPOCH)
    info.compress_type = zipfile.ZIP_STORED
    info.external_attr = 0o644 << 16
    return info


def build_clip(meta: ClipMeta, jpegs: list[bytes]) -> bytes:
    """The clip's ZIP bytes: clip.json, then each frame under the name its record gives."""
    if len(jpegs) != len(meta.frames):
        raise ValueError(f"{len(meta.frames)} frame records but {len(jpegs)} images")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(_entry(CLIP_JSON), meta.model_dump_json())
        for rec, jpeg in zip(meta.frames, jpegs, strict=True):
            zf.writestr(_entry(rec.image), jpeg)
    return buf.getvalue()


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(folder: Path, data: bytes) -> Path:
    """``folder/<sha256>.cfclip`` holding ``data``: written to a part file, fsynced, renamed
    (so a reader or a restart sees the whole clip or none of it), the folder fsynced."""
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"{sha256_hex(data)}{CLIP_SUFFIX}"
    part = folder / f"{PART_PREFIX}{uuid.uuid4().hex}"
    try:
        with part.open("wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(part, final)
    finally:
        part.unlink(missing_ok=True)
    _fsync_dir(folder)
    return final


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def read_clip(path: Path) -> tuple[ClipMeta, list[bytes]]:
    """Open and check a clip: its name is its sha256, clip.json is a valid ``ClipMeta`` and
    every frame it lists is in the ZIP. ClipFileError saying what is wrong otherwise."""
    path = Path(path)
    if not path.name.endswith(CLIP_SUFFIX):
        raise ClipFileError(f"{path}: a clip's name ends with {CLIP_SUFFIX}")
    actual = file_sha256(path)
    if path.name != f"{actual}{CLIP_SUFFIX}":
        raise ClipFileError(f"{path}: its bytes hash to {actual}, not the name's")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            if not names or names[0] != CLIP_JSON:
                raise ClipFileError(f"{path}: the first entry must be {CLIP_JSON}, got {names[:1]}")
            meta = ClipMeta.model_validate(json.loads(zf.read(CLIP_JSON)))
            missing = [r.image for r in meta.frames if r.image not in names]
            if missing:
                raise ClipFileError(f"{path}: frames listed but not in the ZIP: {missing[:3]}")
            return meta, [zf.read(r.image) for r in meta.frames]
    except zipfile.BadZipFile as exc:
        raise ClipFileError(f"{path}: not a ZIP file ({exc})") from exc
    except (json.JSONDecodeError, ValidationError) as exc:
        raise ClipFileError(f"{path}: {CLIP_JSON} is not a valid clip record: {exc}") from exc
