"""The labelling screen in a real browser: a clip of simulated frames whose truth the
simulator knows is uploaded through the real API as its robot; a person drags the row lines
and the horizon onto the true lines with the mouse and saves, and the label the server
stores has the simulator's heading and ratio within the ground-truthing tolerance. Also:
the JavaScript port of the forward model against Python, the live preview's throttle, copying
lines forward with the keys, the reason tap, a refused annotation with the server's reason,
a viewer who cannot label, playing, the way in from the dashboard, and the phone (touch)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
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
    CommandRecord,
    EstimateRecord,
    FrameRecord,
    OdometryRecord,
    PerceptionRecord,
    TriggerRecord,
    build_clip,
)
from sim.render import Renderer
from sim.scenario import scenario_from_dict
from sim.world import FrameTruth, SimWorld, pose_in_lane
from tests.frontend.conftest import PHONE, ApiError, ClipRobot, LiveFleet
from tests.waiting import until

pytestmark = pytest.mark.browser

# The ground-truthing round trip's tolerance (docs/ground-truthing.md: without noise the
# round trip is exact to machine precision; tests assert ≤ 0.05° and ≤ 0.002).
HEADING_TOL_DEG = 0.05
RATIO_TOL = 0.002
CAMERA = Camera.default()  # the robot has no calibration: the server labels with this one
FRAMES = 15
FPS = 15.0  # sim/scenario.py CameraSpec's frame rate
TRIGGER_FRAME = 10  # ~0.7 s before the trigger, 0.3 s after it: a short clip for a test
STAMP0_S = 500.0  # the robot's clock at the first frame
MODEL_ERROR_DEG = 2.5  # the "model" on these frames: the truth plus this, and
MODEL_ERROR_RATIO = 0.04  # this, so its lines are visibly not the person's
INTERVENTION_AT_M = 7.4
# the frames each test labels (the clip is shared by the module's tests)
DRAG_FRAME, COPY_FRAME = 4, 5
REFUSED_FRAME = 8
VIEWER_FRAME = 11
STALKS_FRAME = 13
# the browser's own console line for a refusal the test provokes
REFUSED_LOG = r"status of 422"
HANDLES = [
    ("left_row", 0),
    ("left_row", 1),
    ("right_row", 0),
    ("right_row", 1),
    ("horizon", 0),
    ("horizon", 1),
]


@dataclass(frozen=True)
class SimClip:
    sha256: str
    robot: ClipRobot
    run_id: str
    intervention_id: int
    note: str
    truths: list[FrameTruth]


def _sim_frames() -> tuple[list[bytes], list[FrameTruth]]:
    """FRAMES rendered frames of a robot drifting towards the left row and turning, with
    the simulator's truth of each (a clean early-season field: the horizon is visible)."""
    sc = scenario_from_dict(
        {
            "base": "early-straight",
            "rows": {"row_length_m": 20.0},
            "camera": {"noise_std": 0.0},
            "gaps": {"rate_per_m": 0.0},
        }
    )
    world = SimWorld(sc, CAMERA, render_frames=False, interventions=False)
    renderer = Renderer(world.field, CAMERA)
    jpegs, truths = [], []
    for i in range(FRAMES):
        pose = pose_in_lane(
            world.field, 6.0 + 0.05 * i, 0.46 - 0.012 * i, 3.0 + 0.9 * i, roll_deg=1.5
        )
        truth = world.truth(pose)
        assert truth.annotation is not None and truth.annotation.horizon is not None
        ok, data = cv2.imencode(".jpg", renderer.render(pose), [cv2.IMWRITE_JPEG_QUALITY, 85])
        assert ok
        jpegs.append(data.tobytes())
        truths.append(truth)
    return jpegs, truths


def _clip_file(
    robot_id: int, run_id: str, truths: list[FrameTruth], jpegs: list[bytes]
) -> ClipMeta:
    frames = []
    for i, t in enumerate(truths):
        after = i >= TRIGGER_FRAME
        frames.append(
            FrameRecord(
                index=i,
                stamp_s=STAMP0_S + i / FPS,
                image=f"frames/{i:06d}.jpg",
                width=CAMERA.width,
                height=CAMERA.height,
                perception=PerceptionRecord(
                    heading_deg=t.heading_deg + MODEL_ERROR_DEG,
                    distance_ratio=t.distance_ratio + MODEL_ERROR_RATIO,
                    sigma_heading_deg=1.0 + 0.2 * i,
                    sigma_ratio=0.02 + 0.004 * i,
                ),
                estimate=EstimateRecord(
                    heading_deg=t.heading_deg + 1.0,
                    distance_ratio=t.distance_ratio + 0.02,
                    sigma_heading_deg=0.8,
                    sigma_ratio=0.015,
                    initialised=True,
                ),
                command=CommandRecord(speed_mps=0.0 if after else 0.5, yaw_rate_radps=-0.05),
                odometry=OdometryRecord(
                    distance_m=7.0 + 0.033 * i, speed_mps=0.0 if after else 0.5
                ),
                safety="stop" if after else ("slow" if i >= TRIGGER_FRAME - 3 else "nominal"),
                model_version="sim-0.2",
            )
        )
    stamp = STAMP0_S + TRIGGER_FRAME / FPS
    return ClipMeta(
        robot_id=robot_id,
        run_id=run_id,
        trigger="intervention",
        trigger_stamp_s=stamp,
        intervention_cause="stalk_contact",
        tags=ClipTags(
            field_id=None,
            row="3",
            growth_stage="early",
            distance_m=INTERVENTION_AT_M,
            model_version="sim-0.2",
        ),
        camera=CAMERA.to_dict(),
        triggers=[
            TriggerRecord(
                trigger="intervention",
                stamp_s=stamp,
                intervention_cause="stalk_contact",
                distance_m=INTERVENTION_AT_M,
            )
        ],
        frames=frames,
    )


@pytest.fixture(scope="module")
def sim_clip(live_fleet: LiveFleet, clip_robot: ClipRobot) -> SimClip:
    """The clip of a sim intervention: a run of the clip robot's, an intervention on it at
    INTERVENTION_AT_M, and the clip of it uploaded as the robot (tied to it by the server)."""
    run = live_fleet.api(
        "agronomist", "POST", f"/robots/{clip_robot.id}/runs",
        {"field_id": live_fleet.field_id, "row": "3", "speed_mps": 0.5, "growth_stage": "early"},
    )  # fmt: skip
    note = f"stalk across the lane ({clip_robot.name})"
    intervention = live_fleet.api(
        "agronomist", "POST", f"/runs/{run['id']}/interventions",
        {"distance_along_row_m": INTERVENTION_AT_M, "cause": "stalk_contact", "note": note},
    )  # fmt: skip
    jpegs, truths = _sim_frames()
    meta = _clip_file(clip_robot.id, str(run["id"]), truths, jpegs)
    sha = clip_robot.upload_clip(build_clip(meta, jpegs), meta.without_frames())
    stored = live_fleet.api("viewer", "GET", f"/clips/{sha}")
    assert stored["intervention_id"] == intervention["id"]
    assert stored["calibration"]["default"] is True
    return SimClip(sha, clip_robot, str(run["id"]), intervention["id"], note, truths)


# -- helpers ----------------------------------------------------------------------------------


def _open_clip(page, role: str, clip: SimClip, frame: int) -> None:  # type: ignore[no-untyped-def]
    page.login(role, f"/clips/{clip.sha256}?frame={frame}")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {frame + 1} of {FRAMES}")
    # the frame is drawn once its image has loaded (the note over it is gone)
    expect(page.locator(".frame-note")).to_have_count(0)


def _screen(page, x: float, y: float) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """The viewport point (CSS px) of frame pixel (x, y)."""
    sx, sy = page.get_by_test_id("row-editor").evaluate(
        "(svg, [x, y]) => { const p = new DOMPoint(x, y).matrixTransform(svg.getScreenCTM());"
        " return [p.x, p.y]; }",
        [x, y],
    )
    return float(sx), float(sy)


def _handle(page, key: str, end: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    h = page.get_by_test_id(f"handle-{key}-{end}")
    return float(h.get_attribute("data-x")), float(h.get_attribute("data-y"))


def _drag(
    page, key: str, end: int, to: tuple[float, float], steps: int = 20, shot: str = ""
) -> None:  # type: ignore[no-untyped-def]
    """Drag the handle with the mouse from its centre to frame pixel ``to`` (``shot``: a
    screenshot of that name on the way, the loupe showing, and φ and d seen changing before
    the button is let go)."""
    before = page.get_by_test_id("readout").inner_text()
    page.mouse.move(*_screen(page, *_handle(page, key, end)))
    page.mouse.down()
    page.mouse.move(*_screen(page, *to), steps=steps)
    if shot:
        expect(page.get_by_test_id("readout")).not_to_have_text(before)  # live, mid-drag
        expect(page.get_by_test_id("loupe")).to_have_count(1)
        page.shot(shot)
    page.mouse.up()


def _line(page, key: str) -> list[list[float]]:  # type: ignore[no-untyped-def]
    el = page.get_by_test_id(f"line-{key}")
    return [
        [float(el.get_attribute("data-x1")), float(el.get_attribute("data-y1"))],
        [float(el.get_attribute("data-x2")), float(el.get_attribute("data-y2"))],
    ]


def _labels(fleet: LiveFleet, clip: SimClip, frame: int) -> list[dict[str, Any]]:
    return fleet.api("viewer", "GET", f"/clips/{clip.sha256}/frames/{frame}/labels")["items"]


# -- the tests --------------------------------------------------------------------------------


def test_the_apps_row_projection_matches_cropfollow_rows(page) -> None:  # type: ignore[no-untyped-def]
    """frontend/lib/rows.js (drawing the model's lines, the lines a person starts from)
    gives annotation_from_pose's points, square and non-square pixels, with stalks."""
    own = Camera(fx=300.0, fy=300.0, cx=322.0, cy=236.0, width=640, height=480)
    cases = []
    for cam in (CAMERA, own, own.resized(320, 240)):
        for pose, lane_m, ratio, horizon, far_m in (
            (CameraPose(0.32, 0.0, 10.0, 0.0), 0.76, 0.5, True, 1e4),
            (CameraPose(0.4, 3.0, 15.0, 8.0), 0.76, 0.35, True, 3.0),
            (CameraPose(0.3, -4.0, 12.0, -20.0), 0.7, 0.7, False, 1e4),
        ):
            ann = annotation_from_pose(
                cam, pose, lane_m, ratio, horizon_visible=horizon, row_far_m=far_m
            ).to_dict()
            pose_js = {"height_m": pose.height_m, "roll_deg": pose.roll_deg,
                       "pitch_deg": pose.pitch_deg, "yaw_deg": pose.yaw_deg}  # fmt: skip
            cases.append((cam.to_dict(), pose_js, lane_m, ratio, horizon, far_m, ann))
    page.open("/login")
    got = page.evaluate(
        """async (cases) => {
          const m = await import("/lib/rows.js");
          return cases.map(([cam, pose, lane, ratio, horizonVisible, rowFarM]) =>
            m.annotationFromPose(cam, pose, lane, ratio, { horizonVisible, rowFarM }));
        }""",
        [c[:6] for c in cases],
    )
    for (*_, want), have in zip(cases, got, strict=True):
        assert have["image_size"] == want["image_size"]
        for key in ("left_row", "right_row"):
            np.testing.assert_allclose(have[key], want[key], atol=1e-6)
        if want["horizon"] is None:
            assert have["horizon"] is None
        else:
            np.testing.assert_allclose(have["horizon"], want["horizon"], atol=1e-6)
        assert len(have["stalks"]) == len(want["stalks"]) > 0
        np.testing.assert_allclose(have["stalks"], want["stalks"], atol=1e-6)
    resized = page.evaluate(
        "async (cam) => (await import('/lib/rows.js')).resizedCamera(cam, 320, 240)", own.to_dict()
    )
    assert resized == pytest.approx(own.resized(320, 240).to_dict())


def test_dragging_the_true_lines_stores_the_simulators_truth(page, live_fleet, sim_clip) -> None:  # type: ignore[no-untyped-def]
    truth = sim_clip.truths[DRAG_FRAME]
    want = truth.annotation.to_dict()
    previews: list[float] = []
    page.on(
        "request",
        lambda r: "/api/v1/labels/preview" in r.url and previews.append(time.monotonic()),
    )
    _open_clip(page, "agronomist", sim_clip, DRAG_FRAME)
    expect(page.get_by_test_id("lines-source")).to_contain_text("Started from the model")
    expect(page.get_by_test_id("model-lines")).to_have_count(1)
    # the model's own φ on this frame (the clip's perception record) is off by MODEL_ERROR_DEG
    expect(page.get_by_test_id("frame-facts")).to_contain_text(
        f"{truth.heading_deg + MODEL_ERROR_DEG:.1f}°"
    )
    expect(page.get_by_test_id("readout")).to_have_attribute("data-state", "current")
    moves, started = 0, time.monotonic()
    for key, end in HANDLES:
        _drag(
            page,
            key,
            end,
            tuple(want[key][end]),
            shot="labelling-loupe" if (key, end) == ("left_row", 1) else "",
        )
        moves += 20
    expect(page.get_by_test_id("loupe")).to_have_count(0)
    dragged_s = time.monotonic() - started
    for key, _ in HANDLES[::2]:
        np.testing.assert_allclose(_line(page, key), want[key], atol=1e-3)
    readout = page.get_by_test_id("readout")
    expect(readout).to_have_attribute("data-state", "current")
    shown_heading = float(page.get_by_test_id("readout-heading").inner_text().rstrip("°"))
    assert shown_heading == pytest.approx(truth.heading_deg, abs=0.01 + HEADING_TOL_DEG)
    # the throttle: fewer previews than pointer moves, one every 100 ms at most (the page's
    # own clock when each request started, which has a few ms of jitter), ~10 a second
    during = [t for t in previews if started <= t <= started + dragged_s]
    assert len(during) < moves, (len(during), moves)
    assert len(during) <= dragged_s * 10 + 2, (len(during), dragged_s)
    starts_ms = page.evaluate(
        """() => performance.getEntriesByType("resource")
          .filter((e) => e.name.includes("/api/v1/labels/preview")).map((e) => e.startTime)"""
    )
    # The throttle spaces the calls 100 ms apart; a request's network start comes after the
    # call's own work (a few ms, more on a loaded machine), which shifts single gaps either
    # way without accumulating: five gaps together still span 500 ms less one such shift.
    starts = np.sort(np.asarray(starts_ms, float))
    gaps_ms = np.diff(starts)
    assert len(starts_ms) >= len(during) and gaps_ms.min() >= 60.0, gaps_ms
    assert len(starts) > 6 and np.min(starts[5:] - starts[:-5]) >= 470.0, gaps_ms
    page.shot("labelling-dragged")

    page.get_by_test_id("save").click()
    expect(page.get_by_test_id("saved")).to_contain_text(f"Saved frame {DRAG_FRAME + 1}")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {DRAG_FRAME + 2} of")
    (label,) = _labels(live_fleet, sim_clip, DRAG_FRAME)
    assert label["heading_deg"] == pytest.approx(truth.heading_deg, abs=HEADING_TOL_DEG)
    assert label["distance_ratio"] == pytest.approx(truth.distance_ratio, abs=RATIO_TOL)
    assert label["roll_deg"] == pytest.approx(truth.roll_deg, abs=HEADING_TOL_DEG)
    assert label["pitch_deg"] == pytest.approx(truth.pitch_deg, abs=HEADING_TOL_DEG)
    assert label["labelled_by"] == "user:agronomist" and label["superseded_utc"] is None
    for key in ("left_row", "right_row", "horizon"):
        np.testing.assert_allclose(label["annotation"][key], want[key], atol=1e-3)
    (row,) = live_fleet.rows_of(
        "SELECT heading_deg, labelled_by FROM clip_labels WHERE sha256 = ? AND frame_index = ?",
        sim_clip.sha256,
        DRAG_FRAME,
    )
    assert row == {"heading_deg": label["heading_deg"], "labelled_by": "user:agronomist"}

    # the next frame: the keys copy the lines just saved and save them
    page.keyboard.press("c")
    expect(page.get_by_test_id("lines-source")).to_have_text("Your lines, not saved yet.")
    np.testing.assert_allclose(_line(page, "left_row"), want["left_row"], atol=1e-3)
    page.keyboard.press("s")
    expect(page.get_by_test_id("saved")).to_contain_text(f"Saved frame {COPY_FRAME + 1}")
    (copied,) = _labels(live_fleet, sim_clip, COPY_FRAME)
    assert copied["annotation"] == label["annotation"] | {"image": copied["annotation"]["image"]}
    assert copied["heading_deg"] == pytest.approx(label["heading_deg"], abs=1e-9)
    # back with ←: the saved frame shows its label, not a suggestion
    page.keyboard.press("ArrowLeft")
    page.keyboard.press("ArrowLeft")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {DRAG_FRAME + 1} of")
    expect(page.get_by_test_id("lines-source")).to_contain_text("Saved by agronomist")
    expect(page.get_by_test_id("readout-heading")).to_have_text(f"{label['heading_deg']:.2f}°")
    page.shot("labelling-tablet")


def test_one_tap_gives_the_clip_its_reason(page, live_fleet, sim_clip) -> None:  # type: ignore[no-untyped-def]
    _open_clip(page, "agronomist", sim_clip, 0)
    page.get_by_test_id("reason-gap").click()
    expect(page.get_by_test_id("reason-gap")).to_have_attribute("aria-checked", "true")
    expect(page.get_by_test_id("reason-by")).to_contain_text("said by agronomist")
    clip = live_fleet.api("viewer", "GET", f"/clips/{sim_clip.sha256}")
    assert (clip["reason"], clip["reason_by"]) == ("gap", "user:agronomist")
    page.keyboard.press("6")  # the sixth reason: obstacle
    expect(page.get_by_test_id("reason-obstacle")).to_have_attribute("aria-checked", "true")
    (row,) = live_fleet.rows_of("SELECT reason FROM clips WHERE sha256 = ?", sim_clip.sha256)
    assert row["reason"] == "obstacle"
    audited = live_fleet.rows_of(
        "SELECT actor, action, detail FROM audit WHERE target = ? ORDER BY id",
        f"clip:{sim_clip.sha256}",
    )
    assert [(a["actor"], a["action"], json.loads(a["detail"])) for a in audited[-2:]] == [
        ("user:agronomist", "clip.reason", {"reason": "gap"}),
        ("user:agronomist", "clip.reason", {"reason": "obstacle"}),
    ]


def test_a_refused_annotation_shows_the_servers_reason(page, live_fleet, sim_clip) -> None:  # type: ignore[no-untyped-def]
    page.allow_console_error(REFUSED_LOG)
    _open_clip(page, "agronomist", sim_clip, REFUSED_FRAME)
    expect(page.get_by_test_id("readout")).to_have_attribute("data-state", "current")
    # the horizon dragged far above where the rows meet: ground lines vanish on the horizon
    (x0, _), (x1, _) = _handle(page, "horizon", 0), _handle(page, "horizon", 1)
    _drag(page, "horizon", 0, (x0, 4.0))
    _drag(page, "horizon", 1, (x1, 4.0))
    refusal = page.get_by_test_id("refusal")
    expect(refusal).to_contain_text("annotation refused")
    expect(refusal).to_contain_text("vanishing point")
    expect(page.get_by_test_id("readout")).to_have_attribute("data-state", "refused")
    page.shot("labelling-refused")
    page.get_by_test_id("save").click()
    expect(page.get_by_test_id("save-failed")).to_contain_text("vanishing point")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {REFUSED_FRAME + 1} of")
    assert _labels(live_fleet, sim_clip, REFUSED_FRAME) == []


def test_a_viewer_sees_the_labels_but_cannot_label(page, live_fleet, sim_clip) -> None:  # type: ignore[no-untyped-def]
    truth = sim_clip.truths[VIEWER_FRAME]
    body = truth.annotation.to_dict()
    body.pop("image")
    body["stalks"] = []
    saved = live_fleet.api(
        "agronomist", "PUT", f"/clips/{sim_clip.sha256}/frames/{VIEWER_FRAME}/label",
        {"annotation": body},
    )  # fmt: skip
    assert saved["heading_deg"] == pytest.approx(truth.heading_deg, abs=HEADING_TOL_DEG)
    _open_clip(page, "viewer", sim_clip, VIEWER_FRAME)
    expect(page.get_by_test_id("viewer-notice")).to_contain_text(
        "Agronomists and admins can label frames"
    )
    expect(page.get_by_test_id("save")).to_be_disabled()
    expect(page.get_by_test_id("label-panel")).to_contain_text(
        "agronomists and admins can label frames"
    )
    expect(page.get_by_test_id("reason-gap")).to_be_disabled()
    # the stored label is drawn and its values shown, with no handles to drag
    np.testing.assert_allclose(_line(page, "left_row"), body["left_row"], atol=1e-6)
    expect(page.locator("[data-testid^=handle-]")).to_have_count(0)
    expect(page.get_by_test_id("readout-heading")).to_have_text(f"{saved['heading_deg']:.2f}°")
    page.keyboard.press("s")  # the key does nothing for a viewer either
    page.keyboard.press("1")
    page.shot("labelling-viewer")
    # and the server refuses them anyway
    with pytest.raises(ApiError) as refused:
        live_fleet.api(
            "viewer", "PUT", f"/clips/{sim_clip.sha256}/frames/{VIEWER_FRAME}/label",
            {"annotation": body},
        )  # fmt: skip
    assert refused.value.status == 403
    (label,) = _labels(live_fleet, sim_clip, VIEWER_FRAME)
    assert label["id"] == saved["id"]  # still the agronomist's


def test_the_clip_plays_in_order_with_its_telemetry(page, sim_clip) -> None:  # type: ignore[no-untyped-def]
    _open_clip(page, "viewer", sim_clip, 0)
    cursor = page.locator("[data-testid=chart-heading] svg > line").last
    x_start = float(cursor.get_attribute("x1"))
    shown: list[int] = []
    page.expose_function("frameShown", lambda i: shown.append(i))
    page.evaluate(
        """() => new MutationObserver(() => {
          const m = document.querySelector("[data-testid=frame-pos] strong").textContent;
          window.frameShown(Number(m));
        }).observe(document.querySelector("[data-testid=frame-pos]"), {subtree: true, characterData: true, childList: true})"""
    )
    page.get_by_test_id("play").click()
    expect(page.get_by_test_id("play")).to_have_text("❚❚ Pause")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {FRAMES} of {FRAMES}")
    expect(page.get_by_test_id("play")).to_have_text("▶ Play")  # stopped at the end
    assert shown == sorted(shown) and shown[-1] == FRAMES, shown  # in order, to the last
    assert float(cursor.get_attribute("x1")) > x_start + 100  # the charts' cursor followed
    expect(page.get_by_test_id("frame-facts")).to_contain_text("stop")  # after the trigger
    page.shot("labelling-played", full_page=True)
    # on a laptop: ← steps back, Shift+← ten frames, space plays and pauses
    page.keyboard.press("ArrowLeft")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {FRAMES - 1} of")
    page.keyboard.press("Home")  # not a shortcut: nothing happens
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame {FRAMES - 1} of")
    page.keyboard.press("Shift+ArrowLeft")
    page.keyboard.press("Shift+ArrowLeft")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"Frame 1 of {FRAMES}")
    page.get_by_test_id("speed").click()  # ¼×: the clip plays for 4 s
    expect(page.get_by_test_id("speed")).to_have_text("¼×")
    page.keyboard.press(" ")
    expect(page.get_by_test_id("play")).to_have_text("❚❚ Pause")
    page.keyboard.press(" ")
    expect(page.get_by_test_id("play")).to_have_text("▶ Play")
    expect(page.get_by_test_id("speed")).to_have_text("¼×")  # space was not also its click
    expect(page.get_by_test_id("frame-pos")).not_to_contain_text(f"Frame {FRAMES} of")


def test_the_clip_is_reached_from_its_intervention_and_the_list(page, sim_clip) -> None:  # type: ignore[no-untyped-def]
    page.login("viewer", "/dashboard")
    row = page.locator("[data-testid=interventions-table] tbody tr").filter(has_text=sim_clip.note)
    row.get_by_test_id("intervention-clips").click()
    page.wait_for_url(f"**/clips?intervention_id={sim_clip.intervention_id}")
    table = page.get_by_test_id("clips-table")
    expect(table.locator("tbody tr")).to_have_count(1)
    expect(table.locator("tbody tr")).to_contain_text(sim_clip.robot.name)
    expect(table.locator("tbody tr")).to_contain_text("intervention (stalk contact)")
    page.shot("clips-list")
    # from the main navigation, the list filtered to this robot's clips
    page.locator(".topbar nav").get_by_role("link", name="Clips").click()
    page.wait_for_url("**/clips")
    page.get_by_test_id("filter-robot").select_option(str(sim_clip.robot.id))
    expect(table.locator("tbody tr")).to_have_count(1)
    table.locator("tbody tr").first.click()
    page.wait_for_url(f"**/clips/{sim_clip.sha256}")
    expect(page.get_by_test_id("frame-pos")).to_contain_text(f"of {FRAMES}")


def test_the_clip_screen_on_a_touch_phone(touch_phone_page, live_fleet, sim_clip) -> None:  # type: ignore[no-untyped-def]
    page = touch_phone_page
    _open_clip(page, "agronomist", sim_clip, 2)
    width = page.evaluate("document.scrollingElement.scrollWidth")
    assert width <= PHONE["width"], "the clip screen scrolls sideways on a phone"
    # every control is at least 48 px tall; every handle's target 48 px across
    small = page.evaluate(
        """() => [...document.querySelectorAll("main button, main input, main select, main a.btn")]
          .filter((el) => el.offsetParent !== null)
          .map((el) => [el.textContent.trim() || el.getAttribute("aria-label") || el.id, el.getBoundingClientRect().height])
          .filter(([, h]) => h < 47.5)"""
    )
    assert small == []
    hit = page.locator("[data-testid=handle-left_row-0] circle").first.bounding_box()
    assert hit["width"] >= 48 and hit["height"] >= 48
    page.shot("labelling-phone")
    # a finger drags the left row's near end 30 frame pixels right
    (x, y) = _handle(page, "left_row", 0)
    start, end = _screen(page, x, y), _screen(page, x + 30.0, y)
    cdp = page.context.new_cdp_session(page.pw)
    for kind, (px, py) in [("touchStart", start), ("touchMove", ((start[0] + end[0]) / 2, start[1])),
                           ("touchMove", end), ("touchEnd", end)]:  # fmt: skip
        points = [] if kind == "touchEnd" else [{"x": px, "y": py, "id": 1}]
        cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": points})
    expect(page.get_by_test_id("lines-source")).to_have_text("Your lines, not saved yet.")
    expect(page.get_by_test_id("readout")).to_have_attribute("data-state", "current")
    moved = _line(page, "left_row")[0]
    assert moved[0] == pytest.approx(x + 30.0, abs=0.05) and moved[1] == pytest.approx(y, abs=0.05)
    page.get_by_test_id("label-panel").scroll_into_view_if_needed()
    page.shot("labelling-phone-panel")


def test_late_in_the_season_stalks_stand_in_for_the_horizon(page, live_fleet, sim_clip) -> None:  # type: ignore[no-untyped-def]
    _open_clip(page, "agronomist", sim_clip, STALKS_FRAME)
    expect(page.get_by_test_id("line-horizon")).to_have_count(1)
    page.get_by_test_id("mode-stalks").click()
    expect(page.get_by_test_id("line-horizon")).to_have_count(0)
    stalks = page.locator("[data-testid^=line-stalks-]")
    expect(stalks).to_have_count(4)  # two on each row, where the model's rows put them
    page.get_by_test_id("add-stalk").click()
    expect(stalks).to_have_count(5)
    page.get_by_test_id("remove-stalk").click()
    expect(stalks).to_have_count(4)
    expect(page.get_by_test_id("readout")).to_have_attribute("data-state", "current")
    page.get_by_test_id("save").click()
    expect(page.get_by_test_id("saved")).to_contain_text(f"Saved frame {STALKS_FRAME + 1}")
    (label,) = _labels(live_fleet, sim_clip, STALKS_FRAME)
    assert label["annotation"]["horizon"] is None and len(label["annotation"]["stalks"]) == 4
    # the model's lines on this frame: its φ, d (MODEL_ERROR_* off the truth), and so the label
    truth = sim_clip.truths[STALKS_FRAME]
    assert label["heading_deg"] == pytest.approx(truth.heading_deg + MODEL_ERROR_DEG, abs=0.5)


def test_a_clip_is_kept_from_the_robot_screen(page, live_fleet) -> None:  # type: ignore[no-untyped-def]
    robot = live_fleet.robot_ids[0]
    page.login("agronomist", f"/robots/{robot}")
    page.get_by_test_id("capture").click()
    expect(page.locator(".command-lines")).to_contain_text("Keep a clip of the last seconds")
    (cmd,) = until(
        lambda: live_fleet.rows_of(
            "SELECT name, issued_by FROM commands WHERE robot_id = ? AND name = 'capture_clip' "
            "ORDER BY created_utc DESC LIMIT 1",
            robot,
        ),
        what="the capture command",
    )
    assert cmd == {"name": "capture_clip", "issued_by": "user:agronomist"}
    page.get_by_test_id("run-clips").or_(page.get_by_test_id("robot-clips")).first.click()
    page.wait_for_url("**/clips?*")
    expect(page.get_by_test_id("clips-table")).to_be_visible()
