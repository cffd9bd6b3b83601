"""Frame labels on the server: an annotation drawn from a known camera pose comes back as that
pose's heading and ratio (the real test of the labelling path), refusals store nothing, a new
label replaces the old one and keeps it, the preview writes nothing, and the robot's camera
calibration is the camera the geometry uses."""

from __future__ import annotations

import json
from typing import Any

import pytest

from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import (
    Annotation,
    AnnotationError,
    annotation_from_pose,
    label_from_annotation,
)
from tests.app.test_clips import begin, make_clip, sha, upload
from tests.fleet import Fleet

# The ground-truthing round trip's tolerance (tests/cropfollow/test_rows.py, docs/
# ground-truthing.md): noise-free annotations give the pose back to float arithmetic.
HEADING_TOL_DEG = 0.05
RATIO_TOL = 0.002
LANE_M = 0.76  # corn (DESIGN.md)
POSE = CameraPose(height_m=0.4, roll_deg=3.0, pitch_deg=15.0, yaw_deg=8.0)
RATIO = 0.35
DEFAULT_CAMERA = Camera.default()
# A robot's own camera: square pixels, calibrated at 640x480; its clips are 320x240 resized.
OWN_CAMERA = Camera(fx=300.0, fy=300.0, cx=320.0, cy=240.0, width=640, height=480)


def drawn(
    camera: Camera = DEFAULT_CAMERA,
    pose: CameraPose = POSE,
    ratio: float = RATIO,
    horizon: bool = True,
) -> dict[str, Any]:
    """The annotation a careful person draws on the frame a camera at ``pose`` sees."""
    ann = annotation_from_pose(camera, pose, LANE_M, ratio, horizon_visible=horizon)
    if horizon:  # the horizon alone, as a person marks it early in the season
        ann = Annotation(ann.image, ann.image_size, ann.left_row, ann.right_row, ann.horizon)
    body = ann.to_dict()
    body.pop("image")  # the server names the frame
    return body


@pytest.fixture
def clip(fleet: Fleet) -> str:
    return upload(fleet, make_clip(fleet.robot_id, frames=3))


def put(fleet: Fleet, digest: str, index: int, annotation: Any, role: str = "agronomist") -> Any:
    return fleet.client.put(
        f"/api/v1/clips/{digest}/frames/{index}/label",
        json={"annotation": annotation},
        headers=fleet.auth(role),
    )


def stored_labels(fleet: Fleet) -> list[dict[str, Any]]:
    with fleet.db.read() as conn:
        return [dict(r) for r in conn.execute("SELECT * FROM clip_labels ORDER BY id")]


def assert_pose(values: dict[str, Any], pose: CameraPose = POSE, ratio: float = RATIO) -> None:
    assert values["heading_deg"] == pytest.approx(pose.yaw_deg, abs=HEADING_TOL_DEG)
    assert values["distance_ratio"] == pytest.approx(ratio, abs=RATIO_TOL)
    assert values["roll_deg"] == pytest.approx(pose.roll_deg, abs=HEADING_TOL_DEG)
    assert values["pitch_deg"] == pytest.approx(pose.pitch_deg, abs=HEADING_TOL_DEG)


@pytest.mark.parametrize("horizon", [True, False], ids=["horizon", "stalks"])
def test_a_label_drawn_from_a_known_pose_stores_that_pose(
    fleet: Fleet, clip: str, horizon: bool
) -> None:
    r = put(fleet, clip, 1, drawn(horizon=horizon))
    assert r.status_code == 200, r.text
    answer = r.json()
    assert_pose(answer)
    assert answer["labelled_by"] == "user:agronomist" and answer["superseded_utc"] is None
    assert answer["calibration_id"] is None  # no calibration set: the default camera
    assert answer["camera"] == Camera.default().to_dict()
    assert answer["annotation"]["image"] == f"/api/v1/clips/{clip}/frames/1.jpg"
    assert answer["robot_id"] == fleet.robot_id
    (row,) = stored_labels(fleet)
    assert_pose(row)  # what is stored, not only what was answered
    assert (row["sha256"], row["frame_index"], row["labelled_by"]) == (clip, 1, "user:agronomist")
    assert json.loads(row["annotation"])["left_row"] == [list(p) for p in drawn()["left_row"]]
    got = fleet.client.get(f"/api/v1/clips/{clip}", headers=fleet.auth("viewer")).json()
    assert [label["frame_index"] for label in got["labels"]] == [1]
    assert [f["labelled"] for f in got["frames"]] == [False, True, False]
    assert got["labelled_frames"] == 1


@pytest.mark.parametrize(
    "spoil",
    [
        pytest.param(lambda a: a.update(left_row=a["right_row"], right_row=a["left_row"]), id="swapped"),
        pytest.param(
            lambda a: a.update(horizon=[[p[0], p[1] + 40.0] for p in a["horizon"]]), id="horizon"
        ),
        pytest.param(lambda a: a.update(horizon=None, stalks=[]), id="no-horizon-no-stalks"),
        pytest.param(
            lambda a: a.update(left_row=[[10.0, 10.0], [10.0, 10.0]]), id="a-point-for-a-line"
        ),
    ],
)  # fmt: skip
def test_an_annotation_the_geometry_refuses_is_a_422_with_its_reason(
    fleet: Fleet, clip: str, spoil: Any
) -> None:
    annotation = drawn()
    spoil(annotation)
    with pytest.raises(AnnotationError) as expected:  # the reason cropfollow.rows gives
        label_from_annotation({**annotation, "image": "x"}, Camera.default())
    r = put(fleet, clip, 0, annotation)
    assert r.status_code == 422
    assert r.json()["detail"] == f"annotation refused: {expected.value}"
    assert stored_labels(fleet) == []
    preview = fleet.client.post(
        "/api/v1/labels/preview",
        json={"sha256": clip, "frame_index": 0, "annotation": annotation},
        headers=fleet.auth("agronomist"),
    )
    assert preview.status_code == 422 and preview.json() == r.json()


def test_an_annotation_of_another_size_or_frame_is_refused(fleet: Fleet, clip: str) -> None:
    small = drawn(Camera.default().resized(160, 120))
    r = put(fleet, clip, 0, small)
    assert r.status_code == 422 and "is not the frame's 320x240" in r.json()["detail"]
    assert put(fleet, clip, 3, drawn()).status_code == 404  # the clip has frames 0 to 2
    assert put(fleet, "e" * 64, 0, drawn()).status_code == 404
    shape = put(fleet, clip, 0, {**drawn(), "left_row": [[1, 2, 3]]})
    assert shape.status_code == 422  # not a line at all: the body's own validation
    pending = make_clip(fleet.robot_id, frames=2)

    assert begin(fleet, pending).status_code == 201
    assert put(fleet, sha(pending), 0, drawn()).status_code == 409
    assert stored_labels(fleet) == []


def test_a_new_label_replaces_the_frames_label_and_keeps_it(fleet: Fleet, clip: str) -> None:
    first = put(fleet, clip, 2, drawn()).json()
    other = CameraPose(height_m=0.4, roll_deg=-2.0, pitch_deg=20.0, yaw_deg=-6.0)
    second = put(fleet, clip, 2, drawn(pose=other, ratio=0.6), role="admin").json()
    assert_pose(second, other, 0.6)
    history = fleet.client.get(
        f"/api/v1/clips/{clip}/frames/2/labels", headers=fleet.auth("viewer")
    ).json()
    assert [h["id"] for h in history["items"]] == [second["id"], first["id"]]
    newest, older = history["items"]
    assert newest["superseded_utc"] is None and newest["labelled_by"] == "user:admin"
    assert older["superseded_by"] == second["id"] and older["superseded_utc"]
    assert_pose(older)  # the replaced label keeps its values, who and when
    assert older["labelled_by"] == "user:agronomist"
    rows = stored_labels(fleet)
    assert len(rows) == 2 and sum(r["superseded_utc"] is None for r in rows) == 1
    detail = fleet.client.get(f"/api/v1/clips/{clip}", headers=fleet.auth("viewer")).json()
    assert [label["id"] for label in detail["labels"]] == [second["id"]]
    everything = fleet.client.get(
        "/api/v1/labels?history=true", headers=fleet.auth("viewer")
    ).json()
    assert everything["total"] == 2
    current = fleet.client.get("/api/v1/labels", headers=fleet.auth("viewer")).json()
    assert [label["id"] for label in current["items"]] == [second["id"]]
    mine = fleet.client.get(
        f"/api/v1/labels?robot_id={fleet.other_robot_id}", headers=fleet.auth("viewer")
    ).json()
    assert mine["items"] == []


def test_the_preview_computes_what_a_save_stores_and_writes_nothing(
    fleet: Fleet, clip: str
) -> None:
    body = {"sha256": clip, "frame_index": 0, "annotation": drawn()}
    with fleet.db.read() as conn:
        before = conn.execute("SELECT COUNT(*) FROM audit").fetchone()[0]
    preview = fleet.client.post(
        "/api/v1/labels/preview", json=body, headers=fleet.auth("agronomist")
    )
    assert preview.status_code == 200, preview.text
    assert_pose(preview.json())
    assert stored_labels(fleet) == []
    with fleet.db.read() as conn:
        assert conn.execute("SELECT COUNT(*) FROM audit").fetchone()[0] == before
    saved = put(fleet, clip, 0, drawn()).json()
    for key in ("heading_deg", "distance_ratio", "roll_deg", "pitch_deg", "camera"):
        assert preview.json()[key] == saved[key]


def test_the_robots_calibration_is_the_camera_labels_use(fleet: Fleet, clip: str) -> None:
    c, url = fleet.client, f"/api/v1/robots/{fleet.robot_id}/camera-calibration"
    frames_camera = OWN_CAMERA.resized(320, 240)
    annotation = drawn(frames_camera)
    # with the default camera the same lines mean another pose
    default = put(fleet, clip, 0, annotation).json()
    assert abs(default["heading_deg"] - POSE.yaw_deg) > 1.0
    got = c.get(url, headers=fleet.auth("viewer")).json()
    assert got["default"] and got["id"] is None and got["set_by"] is None
    calibration = {"camera": OWN_CAMERA.to_dict()}
    assert c.put(url, json=calibration, headers=fleet.auth("agronomist")).status_code == 403
    r = c.put(url, json=calibration, headers=fleet.auth("admin"))
    assert r.status_code == 200, r.text
    assert r.json()["camera"] == OWN_CAMERA.to_dict() and not r.json()["default"]
    assert r.json()["set_by"] == "user:admin" and r.json()["id"] is not None
    assert c.get(url, headers=fleet.auth("viewer")).json() == r.json()
    # at 640x480, used resized to the clip's 320x240 frames: the pose comes back
    own = put(fleet, clip, 0, annotation).json()
    assert_pose(own)
    assert own["calibration_id"] == r.json()["id"] and own["camera"] == frames_camera.to_dict()
    # the label it replaced keeps the default camera it was computed with
    older = c.get(f"/api/v1/clips/{clip}/frames/0/labels", headers=fleet.auth("viewer"))
    assert older.json()["items"][1]["heading_deg"] == default["heading_deg"]
    detail = c.get(f"/api/v1/clips/{clip}", headers=fleet.auth("viewer")).json()
    assert detail["calibration"]["id"] == r.json()["id"]
    # the other robot keeps the default camera
    other = c.get(
        f"/api/v1/robots/{fleet.other_robot_id}/camera-calibration", headers=fleet.auth("viewer")
    ).json()
    assert other["default"]
    audit = c.get("/api/v1/audit", headers=fleet.auth("admin")).json()["items"]
    assert audit[0]["action"] == "robot.camera_calibration"


@pytest.mark.parametrize(
    "camera",
    [
        {**OWN_CAMERA.to_dict(), "fx": -1.0},
        {**OWN_CAMERA.to_dict(), "width": 0},
        {**OWN_CAMERA.to_dict(), "lens": "fisheye"},
        {k: v for k, v in OWN_CAMERA.to_dict().items() if k != "cy"},
    ],
    ids=["negative-fx", "zero-width", "unknown-key", "missing-cy"],
)
def test_a_camera_that_is_not_one_is_refused(fleet: Fleet, camera: dict[str, Any]) -> None:
    url = f"/api/v1/robots/{fleet.robot_id}/camera-calibration"
    r = fleet.client.put(url, json={"camera": camera}, headers=fleet.auth("admin"))
    assert r.status_code == 422
    with fleet.db.read() as conn:
        assert conn.execute("SELECT COUNT(*) FROM robot_cameras").fetchone()[0] == 0
    missing = fleet.client.get(
        "/api/v1/robots/999/camera-calibration", headers=fleet.auth("viewer")
    )
    assert missing.status_code == 404


def test_who_may_label(fleet: Fleet, clip: str) -> None:
    for role in ("viewer", "robot"):
        assert put(fleet, clip, 0, drawn(), role=role).status_code == 403
        preview = fleet.client.post(
            "/api/v1/labels/preview",
            json={"sha256": clip, "frame_index": 0, "annotation": drawn()},
            headers=fleet.auth(role),
        )
        assert preview.status_code == 403
    assert put(fleet, clip, 0, drawn(), role="").status_code == 401
    assert stored_labels(fleet) == []
    assert put(fleet, clip, 0, drawn(), role="admin").status_code == 200
    listed = fleet.client.get(f"/api/v1/clips/{clip}/frames/0/labels", headers=fleet.auth("viewer"))
    assert listed.status_code == 200 and listed.json()["total"] == 1


def test_a_lens_calibration_is_kept_and_labels_are_undistorted(fleet: Fleet, clip: str) -> None:
    lens = Camera(fx=300.0, fy=300.0, cx=320.0, cy=240.0, width=640, height=480, k1=-0.2, k2=0.05)
    url = f"/api/v1/robots/{fleet.robot_id}/camera-calibration"
    r = fleet.client.put(url, json={"camera": lens.to_dict()}, headers=fleet.auth("admin"))
    assert r.status_code == 200, r.text
    assert r.json()["camera"]["k1"] == -0.2 and r.json()["camera"]["k2"] == 0.05
    assert fleet.client.get(url, headers=fleet.auth("viewer")).json()["camera"] == lens.to_dict()
    # a person draws on the recorded (distorted) 320x240 frame: the pinhole lines' points
    # where the lens puts them
    frames = lens.resized(320, 240)
    body = drawn(frames)
    for key in ("left_row", "right_row", "horizon"):
        body[key] = [list(p) for p in frames.distort_px(body[key])]
    got = put(fleet, clip, 0, body).json()
    assert_pose(got)
    assert got["camera"] == frames.to_dict()
