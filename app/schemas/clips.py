"""Clips, frame labels and camera calibrations (docs/flywheel.md; docs/server.md, "Clips and
labels"): the clip file's ``clip.json`` as the server reads it, the upload's bodies and
answers, and what people read and send."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer

from app.schemas.base import RequestBody
from cropfollow.camera import DISTORTION_KEYS
from cropfollow.messages import MAX_DISTANCE_M, MAX_ID_CHARS, MAX_INT64, MAX_LABEL_CHARS

ClipTrigger = Literal[
    "intervention", "help_request", "estop", "capture", "high_sigma", "shadow_disagreement"
]
# Why a clip's robot needed help, as a person sees it in the frames (docs/flywheel.md).
ClipReason = Literal[
    "weeds_occlusion",
    "gap",
    "canopy_closure",
    "lodging",
    "end_of_row",
    "obstacle",
    "wrong_row",
    "false_alarm",
]
# uploading: announced, bytes arriving; stored: verified, on disk, listed with its frames.
ClipState = Literal["uploading", "stored"]
SHA256_PATTERN = r"^[0-9a-f]{64}$"
CLIP_FORMAT_VERSION = 1
MAX_STALKS = 100  # stalk lines in one annotation: a person marks a handful
# The JSON a label keeps: an annotation with MAX_STALKS stalks is ~10 KB.
MAX_ANNOTATION_BYTES = 64 * 1024


class _ClipFile(BaseModel):
    """A part of ``clip.json``: keys a newer robot adds are ignored here (they stay in the
    file); NaN and infinity are read as null before validation (JSON has no such numbers)."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)


class CameraIntrinsics(BaseModel):
    """A camera (``cropfollow.camera.Camera.to_dict()``): focal lengths and principal point in
    pixels, for images of ``width`` x ``height``, and its lens distortion (zero: a pinhole)."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    width: int = Field(gt=0, le=100_000)
    height: int = Field(gt=0, le=100_000)
    # lens distortion (OpenCV's order; cropfollow.camera.Camera): kept, never dropped, so
    # that labels of a wide lens's frames are undistorted before the geometry
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @model_serializer(mode="wrap")
    def _pinhole_keys_only(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # a camera without distortion reads as before the lens keys existed (as
        # Camera.to_dict writes it)
        data = handler(self)
        if not any(data.get(k) for k in DISTORTION_KEYS):
            for k in DISTORTION_KEYS:
                data.pop(k, None)
        return data


class ClipTags(_ClipFile):
    field_id: int | None = Field(default=None, le=MAX_INT64)
    row: str | None = Field(default=None, max_length=100)
    growth_stage: Literal["early", "late"] | None = None
    distance_m: float | None = Field(
        default=None,
        ge=-MAX_DISTANCE_M,
        le=MAX_DISTANCE_M,
        description="along the row at the trigger",
    )
    model_version: str | None = Field(default=None, max_length=MAX_LABEL_CHARS)


class ClipMeta(_ClipFile):
    """``clip.json`` without its frames: what a robot's POST names the clip with."""

    format_version: Literal[1]
    robot_id: int | None = Field(
        ge=1, le=MAX_INT64, description="the robot's id (null: a robot not yet registered)"
    )
    run_id: str | None = Field(default=None, max_length=MAX_ID_CHARS)
    trigger: ClipTrigger
    trigger_stamp_s: float = Field(description="the robot's clock at the trigger")
    intervention_cause: str | None = Field(default=None, max_length=MAX_LABEL_CHARS)
    tags: ClipTags = Field(default_factory=ClipTags)
    camera: CameraIntrinsics = Field(description="the robot's camera, for the frames' size")


class FramePerception(_ClipFile):
    heading_deg: float | None = None
    distance_ratio: float | None = None
    sigma_heading_deg: float | None = None
    sigma_ratio: float | None = None


class FrameEstimate(FramePerception):
    initialised: bool | None = None


class FrameCommand(_ClipFile):
    speed_mps: float | None = None
    yaw_rate_radps: float | None = None


class FrameOdometry(_ClipFile):
    distance_m: float | None = None
    speed_mps: float | None = None


class ClipFrameRecord(_ClipFile):
    """One frame of ``clip.json``: its image in the ZIP and the agent's state at it."""

    index: int = Field(ge=0, description="the frame's position in the clip: 0, 1, 2, …")
    stamp_s: float = Field(description="capture time, the robot's clock")
    image: str = Field(min_length=1, max_length=200, description="its entry: frames/000000.jpg")
    width: int = Field(gt=0, le=100_000)
    height: int = Field(gt=0, le=100_000)
    perception: FramePerception | None = None
    estimate: FrameEstimate | None = None
    command: FrameCommand | None = None
    odometry: FrameOdometry | None = None
    safety: str | None = Field(default=None, max_length=MAX_LABEL_CHARS)
    model_version: str | None = Field(default=None, max_length=MAX_LABEL_CHARS)


class ClipFile(ClipMeta):
    """``clip.json``: the clip's metadata and its frames in time order."""

    frames: list[ClipFrameRecord]


# -- the upload (a robot) ------------------------------------------------------------------


class ClipBegin(RequestBody):
    sha256: str = Field(pattern=SHA256_PATTERN, description="of the whole .cfclip file, hex")
    bytes: int = Field(ge=1, le=MAX_INT64, description="the file's size")
    meta: ClipMeta = Field(description="clip.json without its frames")


class ClipUpload(BaseModel):
    """Where an upload stands: send from ``offset`` (nothing more when ``complete``)."""

    sha256: str
    bytes: int
    offset: int = Field(description="bytes the server holds; the next PATCH's Upload-Offset")
    complete: bool = Field(description="stored and verified: nothing to send")
    requested: bool = Field(description="a person asked for this clip: send it first")


# -- people --------------------------------------------------------------------------------


class ClipPublic(BaseModel):
    sha256: str
    robot_id: int
    run_id: str | None
    intervention_id: int | None = Field(
        description="the intervention this clip shows (docs/server.md, the matching rule)"
    )
    trigger: ClipTrigger
    trigger_stamp_s: float | None
    intervention_cause: str | None
    tags: dict[str, Any] = Field(description="the clip's tags as the robot sent them")
    field_id: int | None
    row: str | None
    growth_stage: str | None
    distance_m: float | None
    model_version: str | None
    frame_count: int | None = Field(description="frames in the clip; null until stored")
    frame_width: int | None
    frame_height: int | None
    bytes: int
    bytes_received: int
    state: ClipState
    requested: bool
    requested_by: str | None
    requested_utc: str | None
    reason: ClipReason | None
    reason_by: str | None
    reason_utc: str | None
    refused: str | None = Field(description="why the last completed upload was refused")
    labelled_frames: int = Field(description="frames with a current label")
    created_utc: str
    updated_utc: str
    stored_utc: str | None
    download_url: str | None = Field(description="the .cfclip file, once stored")


class ClipFrame(ClipFrameRecord):
    url: str = Field(
        description="/api/v1/clips/{sha256}/frames/{index}.jpg: with the bearer header, or "
        "?ticket= from POST /clips/{sha256}/frame-ticket in an <img>"
    )
    labelled: bool = Field(description="the frame has a current label")


class LabelPublic(BaseModel):
    """A frame's label: the annotation and what the ground-truthing geometry made of it."""

    id: int
    sha256: str
    frame_index: int
    robot_id: int
    run_id: str | None
    annotation: dict[str, Any] = Field(
        description="cropfollow.rows.Annotation: image, image_size, left_row, right_row, "
        "horizon (or null) and stalks, in pixels"
    )
    heading_deg: float
    distance_ratio: float
    roll_deg: float
    pitch_deg: float
    camera: CameraIntrinsics = Field(description="the camera the values were computed with")
    calibration_id: int | None = Field(
        description="the robot's calibration used; null: the default camera"
    )
    labelled_by: str
    labelled_utc: str
    superseded_utc: str | None = Field(description="null while it is the frame's label")
    superseded_by: int | None
    frame_url: str


class CameraCalibration(BaseModel):
    """The camera a robot's frames are labelled with."""

    robot_id: int
    camera: CameraIntrinsics
    default: bool = Field(description="none is set: cropfollow.camera.Camera.default()")
    id: int | None = Field(description="the calibration row; null for the default")
    set_by: str | None
    set_utc: str | None


class ClipDetail(ClipPublic):
    camera: CameraIntrinsics | None = Field(description="the camera clip.json names")
    calibration: CameraCalibration = Field(description="what labels are computed with now")
    frames: list[ClipFrame] = Field(description="clip.json's frames (none until stored)")
    labels: list[LabelPublic] = Field(description="each labelled frame's current label")


class ClipReasonSet(RequestBody):
    reason: ClipReason | None = Field(description="null clears it")


class ClipFrameTicket(BaseModel):
    sha256: str
    ticket: str = Field(
        description="for ?ticket= on this clip's frame URLs (an <img> cannot send a header): "
        "many uses, for expires_in_s; never the access token"
    )
    expires_in_s: float


Point = tuple[float, float]
Segment = tuple[Point, Point]


class AnnotationBody(BaseModel):
    """One frame's annotation in pixels (x right, y down, origin at the top-left pixel):
    the two row lines and the horizon, or (horizon null) at least two vertical stalks."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    image: str | None = Field(
        default=None, max_length=200, description="the frame's image; default: clip.json's"
    )
    image_size: tuple[int, int] = Field(description="[width, height]: the frame's")
    left_row: Segment
    right_row: Segment
    horizon: Segment | None = None
    stalks: list[Segment] = Field(default_factory=list, max_length=MAX_STALKS)


class LabelSave(RequestBody):
    annotation: AnnotationBody


class LabelPreviewRequest(RequestBody):
    sha256: str = Field(pattern=SHA256_PATTERN)
    frame_index: int = Field(ge=0, le=MAX_INT64)
    annotation: AnnotationBody


class LabelComputed(BaseModel):
    """What an annotation gives, computed and not stored (the preview)."""

    heading_deg: float
    distance_ratio: float
    roll_deg: float
    pitch_deg: float
    camera: CameraIntrinsics
    calibration_id: int | None


class CameraIn(CameraIntrinsics):
    """A camera as a request names it: a camera file's keys (its comment is not kept)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    comment: str | None = Field(default=None, max_length=2000, description="not kept")


class CalibrationSet(RequestBody):
    camera: CameraIn = Field(
        description="cropfollow.camera.Camera's dict, calibrated at its width x height "
        "(frames of another size use it resized)"
    )
