"""The model's rows over a wide lens's frames (frontend/lib/rows.js, docs/app.md "The model's
rows"): the JavaScript lens distortion against ``cropfollow.camera.Camera.distort_px``, a
pinhole camera's lines unchanged, the curved model rows on the review screen of a robot whose
calibration has distortion, and a label on such a frame shown where it was drawn (recorded
pixels) while the server's φ and d are the model's."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
import pytest
from playwright.sync_api import expect

from cropfollow.camera import Camera, CameraPose
from cropfollow.rows import annotation_from_pose
from robot_agent.clips.clipfile import (
    ClipMeta,
    ClipTags,
    EstimateRecord,
    FrameRecord,
    OdometryRecord,
    PerceptionRecord,
    TriggerRecord,
    build_clip,
)
from sim.dataset_camera import LensRemap
from sim.render import Renderer
from sim.scenario import scenario_from_dict
from sim.world import FrameTruth, SimWorld, pose_in_lane
from tests.frontend.conftest import ClipRobot, LiveFleet

pytestmark = pytest.mark.browser

PX_TOL = 1e-6  # the JavaScript against numpy: the same formula in doubles
CHORD_TOL_PX = 0.1  # a curved row cut at the frame's edge between two of its 24 points
HEADING_TOL_DEG = 0.05  # docs/ground-truthing.md's round-trip tolerances
RATIO_TOL = 0.002
# A wide cheap lens: OpenCV's calibration sample's barrel terms (k1 ≈ −0.28, k2 ≈ 0.07), a
# slightly decentred lens's tangential ones, on the default camera's non-square pixels with
# the focal lengths grown so the recorded frame keeps about its field of view
K1, K2, P1, P2 = -0.28, 0.07, 8.0e-4, -5.0e-4
# what the page draws the model with when the clip has no label (frontend/views/clip.js)
MOUNT_HEIGHT_M, MOUNT_PITCH_DEG, LANE_WIDTH_M = 0.32, 10.0, 0.76
DRAFT_ROW_FAR_M = 3.0
FRAMES = 3
FPS = 15.0
VIEW_FRAME, LABEL_FRAME = 1, 2  # LABEL_FRAME is the last: saving stays on it


def _lens_camera() -> Camera:
    pin = Camera.default()
    t = (pin.width / 2) / pin.fx  # tan of half the horizontal field of view
    grow = 1.0 / (1.0 + K1 * t**2 + K2 * t**4)
    return replace(pin, fx=pin.fx * grow, fy=pin.fy * grow, k1=K1, k2=K2, p1=P1, p2=P2)


LENS = _lens_camera()


def _pinhole(cam: Camera) -> Camera:
    return replace(cam, k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0)


def _line_distance_px(points: np.ndarray, segment: list[list[float]]) -> np.ndarray:
    """Each point's distance to the infinite line through ``segment``."""
    (x1, y1), (x2, y2) = segment
    n = np.array([y1 - y2, x2 - x1]) / np.hypot(x2 - x1, y2 - y1)
    return np.abs((points - [x1, y1]) @ n)


def _assert_on_row(points: np.ndarray, cam: Camera, pinhole_row: list[list[float]]) -> None:
    """Each drawn point undistorts onto the row's pinhole line: the sampled points exactly,
    the ends cut at the frame's border within CHORD_TOL_PX (the cut falls on the chord between
    two samples of the curve)."""
    off = _line_distance_px(cam.undistort_px(points), pinhole_row)
    cut = np.array([_on_border(p, cam) for p in points])
    assert cut[0] and not cut[1:-1].any(), cut
    assert off[~cut].max() < PX_TOL, off
    assert off[cut].max() < CHORD_TOL_PX, off


def _on_border(p: np.ndarray, cam: Camera) -> bool:
    return bool(
        np.isclose(p[0], -0.5)
        or np.isclose(p[0], cam.width - 0.5)
        or np.isclose(p[1], -0.5)
        or np.isclose(p[1], cam.height - 0.5)
    )


def _js(page, script: str, arg: Any) -> Any:  # type: ignore[no-untyped-def]
    """``script`` (an expression of ``m``, lib/rows.js, and ``arg``) evaluated on the page."""
    return page.evaluate(
        f"async (arg) => {{ const m = await import('/lib/rows.js'); return {script}; }}", arg
    )


# -- lib/rows.js against Python -----------------------------------------------------------------


def test_the_lens_distortion_matches_camera_distort_px(page) -> None:  # type: ignore[no-untyped-def]
    """distortPx is Camera.distort_px (all five coefficients, non-square pixels, points out to
    the corners and beyond), and a resized camera keeps its lens."""
    cam = replace(LENS, k3=-0.01)
    xs, ys = np.meshgrid(np.linspace(-40, cam.width + 40, 7), np.linspace(-30, cam.height + 30, 5))
    points = np.column_stack([xs.ravel(), ys.ravel()])
    page.open("/login")
    got = _js(page, "m.distortPx(arg[0], arg[1])", [cam.to_dict(), points.tolist()])
    want = cam.distort_px(points)
    assert np.abs(want - points).max() > 5.0  # the lens moves points visibly
    np.testing.assert_allclose(got, want, rtol=0, atol=PX_TOL)
    resized = _js(page, "m.resizedCamera(arg, 640, 480)", cam.to_dict())
    assert resized == pytest.approx(cam.resized(640, 480).to_dict())
    assert _js(page, "[m.hasDistortion(arg[0]), m.hasDistortion(arg[1])]",
               [cam.to_dict(), {**_pinhole(cam).to_dict(), "k1": 0.0}]) == [True, False]  # fmt: skip


def test_a_pinhole_camera_draws_the_model_rows_as_before(page) -> None:  # type: ignore[no-untyped-def]
    """Without distortion (keys absent or zero) the model's rows are annotation_from_pose's
    two segments, and the lines a person starts from are not moved."""
    pose = CameraPose(0.32, 2.0, 10.0, 6.0)
    page.open("/login")
    for cam in (Camera.default(), Camera(300.0, 300.0, 322.0, 236.0, 640, 480)):
        want = annotation_from_pose(cam, pose, LANE_WIDTH_M, 0.4, horizon_visible=False)
        pose_js = {"height_m": 0.32, "roll_deg": 2.0, "pitch_deg": 10.0, "yaw_deg": 6.0}
        for cam_js in (cam.to_dict(), {**cam.to_dict(), "k1": 0, "k2": 0, "p1": 0, "p2": 0}):
            got = _js(
                page,
                "[m.modelRowPaths(arg[0], arg[1], arg[2], arg[3]),"
                " m.annotationFromPose(arg[0], arg[1], arg[2], arg[3], {rowFarM: 3})]"
                ".map((x, i) => i ? JSON.stringify(m.distortLines(arg[0], x)) === JSON.stringify(x) : x)",
                [cam_js, pose_js, LANE_WIDTH_M, 0.4],
            )
            paths, untouched = got
            for key in ("left_row", "right_row"):
                assert len(paths[key]) == 2
                np.testing.assert_allclose(paths[key], getattr(want, key), rtol=0, atol=PX_TOL)
            assert untouched is True


def test_a_lens_curves_the_model_rows_as_distort_px_does(page) -> None:  # type: ignore[no-untyped-def]
    """Through a lens each model row is its pinhole line distorted: every drawn point
    undistorts onto annotation_from_pose's pinhole row, inside the frame, reaching its edge
    and the vanishing point; the lines a person starts from are distort_px of the pinhole
    ones."""
    pin = _pinhole(LENS)
    pose = CameraPose(0.32, 1.5, 11.0, 7.0)
    pose_js = {"height_m": 0.32, "roll_deg": 1.5, "pitch_deg": 11.0, "yaw_deg": 7.0}
    rows = annotation_from_pose(pin, pose, LANE_WIDTH_M, 0.4, horizon_visible=False)
    draft = annotation_from_pose(pin, pose, LANE_WIDTH_M, 0.4, row_far_m=3.0).to_dict()
    page.open("/login")
    paths, drafted = _js(
        page,
        "[m.modelRowPaths(arg[0], arg[1], 0.76, 0.4),"
        " m.distortLines(arg[0], m.annotationFromPose(arg[0], arg[1], 0.76, 0.4, {rowFarM: 3}))]",
        [LENS.to_dict(), pose_js],
    )
    vanishing = LENS.distort_px([rows.left_row[1]])[0]  # the rows meet there (pinhole: too)
    for key in ("left_row", "right_row"):
        pts = np.array(paths[key])
        assert len(pts) > 10
        assert np.all(
            (pts >= -0.5 - 1e-9) & (pts <= [LENS.width - 0.5 + 1e-9, LENS.height - 0.5 + 1e-9])
        )
        _assert_on_row(pts, LENS, getattr(rows, key))
        # curved: the drawn points are not on one straight line in the recorded frame, nor
        # where the pinhole's line is
        assert _line_distance_px(pts, [pts[0].tolist(), pts[-1].tolist()]).max() > 0.5
        assert _line_distance_px(pts, getattr(rows, key)).max() > 1.0
        assert np.hypot(*(pts[-1] - vanishing)) < 0.5  # both rows run to the vanishing point
    for key in ("left_row", "right_row", "horizon"):
        np.testing.assert_allclose(drafted[key], LENS.distort_px(draft[key]), rtol=0, atol=PX_TOL)


# -- the review screen of a robot with a lens ---------------------------------------------------


@dataclass(frozen=True)
class LensClip:
    sha256: str
    robot: ClipRobot
    truths: list[FrameTruth]


def _lens_frames() -> tuple[list[bytes], list[FrameTruth]]:
    """FRAMES frames as LENS records them (the pinhole canvas rendered, then remapped as
    sim/dataset.py does), the camera drifting and turning in the lane, with their truth."""
    sc = scenario_from_dict(
        {
            "base": "early-straight",
            "rows": {"row_length_m": 20.0},
            "camera": {"noise_std": 0.0},
            "gaps": {"rate_per_m": 0.0},
        }
    )
    lens = LensRemap(LENS)
    world = SimWorld(sc, lens.canvas, render_frames=False, interventions=False)
    renderer = Renderer(world.field, lens.canvas)
    jpegs, truths = [], []
    for i in range(FRAMES):
        pose = pose_in_lane(world.field, 6.0 + 0.1 * i, 0.42 + 0.03 * i, 6.0 - 3.0 * i)
        ok, data = cv2.imencode(".jpg", lens.apply(renderer.render(pose)))
        assert ok
        jpegs.append(data.tobytes())
        truths.append(world.truth(pose, annotation=False))
    return jpegs, truths


def _clip_meta(robot_id: int, truths: list[FrameTruth]) -> ClipMeta:
    frames = [
        FrameRecord(
            index=i,
            stamp_s=100.0 + i / FPS,
            image=f"frames/{i:06d}.jpg",
            width=LENS.width,
            height=LENS.height,
            # the model exactly right: its rows should lie on the frame's rows
            perception=PerceptionRecord(
                heading_deg=t.heading_deg,
                distance_ratio=t.distance_ratio,
                sigma_heading_deg=1.0,
                sigma_ratio=0.02,
            ),
            estimate=EstimateRecord(
                heading_deg=t.heading_deg,
                distance_ratio=t.distance_ratio,
                sigma_heading_deg=0.8,
                sigma_ratio=0.015,
                initialised=True,
            ),
            command=None,
            odometry=OdometryRecord(distance_m=6.0 + 0.1 * i, speed_mps=0.5),
            safety="nominal",
            model_version="sim-0.2",
        )
        for i, t in enumerate(truths)
    ]
    return ClipMeta(
        robot_id=robot_id,
        run_id=None,
        trigger="capture",
        trigger_stamp_s=100.0,
        intervention_cause=None,
        tags=ClipTags(
            field_id=None, row="2", growth_stage="early", distance_m=6.0, model_version="sim-0.2"
        ),
        camera=LENS.to_dict(),
        triggers=[
            TriggerRecord(trigger="capture", stamp_s=100.0, intervention_cause=None, distance_m=6.0)
        ],
        frames=frames,
    )


@pytest.fixture(scope="module")
def lens_clip(live_fleet: LiveFleet) -> LensClip:
    """A robot of its own whose calibration has LENS's distortion, and a clip of its."""
    made = live_fleet.api("admin", "POST", "/robots", {"name": f"lens-{uuid.uuid4().hex[:6]}"})
    robot = ClipRobot(live_fleet, made["id"], made["name"], made["key"])
    live_fleet.api(
        "admin", "PUT", f"/robots/{robot.id}/camera-calibration", {"camera": LENS.to_dict()}
    )
    jpegs, truths = _lens_frames()
    meta = _clip_meta(robot.id, truths)
    sha = robot.upload_clip(build_clip(meta, jpegs), meta.without_frames())
    stored = live_fleet.api("viewer", "GET", f"/clips/{sha}")
    assert stored["calibration"]["camera"] == pytest.approx(LENS.to_dict())
    return LensClip(sha, robot, truths)


def _open(page, role: str, clip: LensClip, frame: int) -> None:  # type: ignore[no-untyped-def]
    page.login(role, f"/clips/{clip.sha256}?frame={frame}")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {frame + 1} of {FRAMES}")
    expect(page.locator(".frame-note")).to_have_count(0)


def _model_paths(page) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    """The drawn model rows' points (frame pixels), left then right."""
    got = page.get_by_test_id("model-lines").evaluate(
        """(g) => [...g.children].map((row) => {
          const el = row.lastElementChild;
          if (el.tagName === "line") return [["x1", "y1"], ["x2", "y2"]].map(
            (k) => k.map((a) => Number(el.getAttribute(a))));
          return el.getAttribute("points").trim().split(/\\s+/).map((p) => p.split(",").map(Number));
        })"""
    )
    return [np.array(p) for p in got]


def test_the_review_screen_curves_the_model_rows_with_the_robots_lens(page, lens_clip) -> None:  # type: ignore[no-untyped-def]
    truth = lens_clip.truths[VIEW_FRAME]
    _open(page, "viewer", lens_clip, VIEW_FRAME)
    expect(page.get_by_test_id("model-lines")).to_have_count(1)
    pose = CameraPose(MOUNT_HEIGHT_M, 0.0, MOUNT_PITCH_DEG, truth.heading_deg)
    rows = annotation_from_pose(
        _pinhole(LENS), pose, LANE_WIDTH_M, truth.distance_ratio, horizon_visible=False
    )
    drawn = _model_paths(page)
    assert len(drawn) == 2
    for pts, key in zip(drawn, ("left_row", "right_row"), strict=True):
        assert len(pts) > 10, pts  # a polyline, not the pinhole's straight line
        _assert_on_row(pts, LENS, getattr(rows, key))
        # where the pinhole line would be drawn, the lens's row is visibly elsewhere
        assert _line_distance_px(pts, getattr(rows, key)).max() > 3.0
    page.shot("lens-model-rows")


def test_a_label_on_a_lens_frame_is_shown_where_it_was_drawn(page, live_fleet, lens_clip) -> None:  # type: ignore[no-untyped-def]
    """The suggested lines are the model's, where the lens put them; saved unchanged, the
    server (which undistorts them) gives the model's φ and d, stores the recorded pixels,
    and the screen shows the stored label there."""
    truth = lens_clip.truths[LABEL_FRAME]
    _open(page, "agronomist", lens_clip, LABEL_FRAME)
    expect(page.get_by_test_id("lines-source")).to_contain_text("Started from the model")
    pose = CameraPose(MOUNT_HEIGHT_M, 0.0, MOUNT_PITCH_DEG, truth.heading_deg)
    draft = annotation_from_pose(
        _pinhole(LENS), pose, LANE_WIDTH_M, truth.distance_ratio, row_far_m=DRAFT_ROW_FAR_M
    ).to_dict()
    for key in ("left_row", "right_row", "horizon"):
        h = [page.get_by_test_id(f"handle-{key}-{end}") for end in (0, 1)]
        shown = [[float(e.get_attribute("data-x")), float(e.get_attribute("data-y"))] for e in h]
        np.testing.assert_allclose(shown, LENS.distort_px(draft[key]), rtol=0, atol=PX_TOL)
    page.shot("lens-label-suggested")
    page.get_by_test_id("save").click()
    # the clip's last frame: the screen stays on it and shows the label it saved
    expect(page.get_by_test_id("lines-source")).to_contain_text("Saved by agronomist")
    (label,) = live_fleet.api(
        "viewer", "GET", f"/clips/{lens_clip.sha256}/frames/{LABEL_FRAME}/labels"
    )["items"]
    assert label["heading_deg"] == pytest.approx(truth.heading_deg, abs=HEADING_TOL_DEG)
    assert label["distance_ratio"] == pytest.approx(truth.distance_ratio, abs=RATIO_TOL)
    assert label["camera"] == pytest.approx(LENS.to_dict())
    for key in ("left_row", "right_row", "horizon"):  # stored as drawn: recorded pixels
        np.testing.assert_allclose(label["annotation"][key], LENS.distort_px(draft[key]), atol=1e-9)
    # a fresh page draws the stored label at its recorded pixels
    page.reload()
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {LABEL_FRAME + 1} of")
    expect(page.get_by_test_id("lines-source")).to_contain_text("Saved by agronomist")
    for key in ("left_row", "right_row", "horizon"):
        el = page.get_by_test_id(f"line-{key}")
        shown = [[float(el.get_attribute(f"data-{a}{n}")) for a in "xy"] for n in (1, 2)]
        np.testing.assert_allclose(shown, label["annotation"][key], rtol=0, atol=1e-9)
