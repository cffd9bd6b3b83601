"""The sun in the field look: its pixel is where the camera model puts it, it glares only
when it is in or near the view, and leaves over it hide the disc but not all of its glare."""

from __future__ import annotations

import math

import cv2
import numpy as np

from cropfollow.camera import Camera
from sim.field import generate_field
from sim.render import CameraWorldPose
from sim.render_field import LEAF_GLOW_SHARE, FieldRenderer, sun_view
from sim.scenario import scenario_from_dict

CAM = Camera.default()


def _renderer(base: str, elevation_deg: float, azimuth_deg: float) -> FieldRenderer:
    sc = scenario_from_dict(
        {
            "base": base,
            "rows": {"row_length_m": 20.0},
            "lighting": {
                "sun_elevation_deg": elevation_deg,
                "sun_azimuth_deg": azimuth_deg,
                "overcast": 0.0,
            },
            "camera": {"noise_std": 0.0},
            "render": {
                "look": "field",
                "exposure_ev_jitter": 0.0,
                "gamma_jitter": 0.0,
                "white_balance_jitter": 0.0,
                "jpeg_quality": 0,
            },
        }
    )
    return FieldRenderer(generate_field(sc), CAM)


def _pose(fr: FieldRenderer, yaw_rad: float, s_m: float = 8.0) -> CameraWorldPose:
    x, y, h = (float(v) for v in fr.field.centre.at(s_m))
    sc = fr.field.scenario
    return CameraWorldPose(x, y, sc.camera.height_m, h + yaw_rad, math.radians(sc.camera.pitch_deg))


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)


def _pair(fr: FieldRenderer, pose: CameraWorldPose) -> tuple[np.ndarray, np.ndarray]:
    fr.glare_on = False
    off = fr.render(pose)
    fr.glare_on = True
    on = fr.render(pose)
    return off, on


def test_sun_pixel_is_the_pinhole_projection_and_the_glare_peaks_there() -> None:
    # A low sun 12° to the left of straight ahead, 8° up, over early corn (open sky).
    fr = _renderer("early-straight", 8.0, 12.0)
    pose = _pose(fr, 0.0)
    r = pose.camera_from_world()
    el, az = math.radians(8.0), math.radians(12.0)
    d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    p = CAM.K @ (r @ d)
    u, v = p[0] / p[2], p[1] / p[2]
    view = sun_view(CAM, r, d)
    assert view.in_frame and view.outside_deg == 0.0
    assert abs(view.u_px - u) < 1e-6 and abs(view.v_px - v) < 1e-6
    assert u < CAM.cx - 20  # to the left (azimuth counter-clockwise), above the centre
    assert v < CAM.cy - 20
    off, on = _pair(fr, pose)
    assert fr.last_glare > 0.7  # clear sky: the disc is open
    # The frame is brightest (over a few pixels) at the sun, and the glare made it brighter.
    glow = cv2.GaussianBlur(_grey(on), (0, 0), 4.0)
    vy, vx = np.unravel_index(int(np.argmax(glow)), glow.shape)
    assert math.hypot(vx - u, vy - v) < 5.0, ((vx, vy), (u, v))
    assert glow[vy, vx] > cv2.GaussianBlur(_grey(off), (0, 0), 4.0)[vy, vx] + 10


def test_no_disc_and_no_glare_with_the_sun_behind_or_far_to_the_side() -> None:
    fr = _renderer("early-straight", 8.0, 0.0)
    for yaw in (math.pi, 0.5 * math.pi, -0.6 * math.pi):
        pose = _pose(fr, yaw)
        view = sun_view(CAM, pose.camera_from_world(), fr.sun_dir_true)
        assert not view.in_frame and view.outside_deg > 30.0
        off, on = _pair(fr, pose)
        # At most a faint veil: under one grey level anywhere.
        assert np.abs(on.astype(int) - off.astype(int)).max() <= 1
        assert fr.last_glare < 0.02


def test_glare_raises_the_black_level_only_when_the_sun_is_in_or_near_view() -> None:
    fr = _renderer("early-straight", 6.0, 0.0)
    lifts = {}
    for name, yaw in (("in view", 0.0), ("just outside", math.radians(-58.0)), ("behind", math.pi)):
        pose = _pose(fr, yaw)
        off, on = _pair(fr, pose)
        lifts[name] = np.percentile(_grey(on), 2) - np.percentile(_grey(off), 2)
        if name == "just outside":
            view = sun_view(CAM, pose.camera_from_world(), fr.sun_dir_true)
            assert not view.in_frame and 0.0 < view.outside_deg < 15.0, view
    assert lifts["in view"] > 15.0, lifts  # the veil lifts the blacks
    assert lifts["in view"] > lifts["just outside"] > 1.0, lifts
    assert lifts["behind"] < 0.5, lifts
    # And the contrast falls: the frame's grey spread shrinks relative to its mean.
    pose = _pose(fr, 0.0)
    off, on = _pair(fr, pose)
    p_off, p_on = np.percentile(_grey(off), [5, 95]), np.percentile(_grey(on), [5, 95])
    assert p_on[1] / p_on[0] < 0.8 * (p_off[1] / p_off[0])


def test_leaves_over_the_sun_hide_the_disc_but_not_all_its_glare() -> None:
    fr = _renderer("early-straight", 8.0, 12.0)
    pose = _pose(fr, 0.0)
    view = sun_view(CAM, pose.camera_from_world(), fr.sun_dir_true)
    dark = np.full((CAM.height, CAM.width, 3), 20, np.uint8)
    frames, strengths = [], []
    for visible in (1.0, 0.0):
        img = dark.copy()
        strengths.append(fr._glare(img, view, visible, (8.0, 0.0, 0.0, 0.32)))
        frames.append(_grey(img))
    assert abs(strengths[1] / strengths[0] - LEAF_GLOW_SHARE) < 1e-9
    u, v = round(view.u_px), round(view.v_px)
    clear, covered = frames[0][v, u], frames[1][v, u]
    assert clear >= 250  # the open disc clips
    assert 20 + 10 < covered < clear - 60  # behind leaves: weaker, but still glowing
    # Under a closed canopy (late corn) a sun low down the row is mostly behind leaves.
    fr = _renderer("late-straight", 6.0, 0.0)
    strength = []
    for s in np.linspace(3.0, 15.0, 7):
        fr.render(_pose(fr, 0.0, float(s)))
        strength.append(fr.last_glare)
    assert 0.0 < np.mean(strength) < 0.7, strength
