"""The field look's speed-ups keep what they replace: the tone curve folded into the scene,
the rolling shutter as sheared strips, far trifoliates as one polygon, far shade levels."""

from __future__ import annotations

import cv2
import numpy as np

from cropfollow.camera import Camera
from sim.field import generate_field
from sim.render import FrameEffects
from sim.render_field import (
    FAR_SHADE_BAND,
    READOUT_OVER_EXPOSURE,
    SHADE_LEVELS,
    SOY_MERGED_FROM_M,
    FieldRenderer,
)
from sim.scenario import scenario_from_dict

CAM = Camera.default()


def _renderer(base: str, **render) -> FieldRenderer:
    spec = {
        "look": "field",
        "exposure_ev_jitter": 0.0,
        "gamma_jitter": 0.0,
        "white_balance_jitter": 0.0,
        **render,
    }
    sc = scenario_from_dict({"base": base, "rows": {"row_length_m": 25.0}, "render": spec})
    return FieldRenderer(generate_field(sc), CAM)


def test_tone_curve_folded_into_the_scene_is_the_curve_after_exposure() -> None:
    # A flat scene of linear value 60 is drawn from tone-curved colours; the camera's one
    # multiply must give what exposure then the curve give: 255·(92/255)^(1/γ) (the
    # auto-exposure takes the mean to 92), and a brighter patch must clip.
    gamma = 1.6
    fr = _renderer("early-straight", gamma=gamma, vignetting=0.0)
    curve = np.rint(255.0 * (np.arange(256) / 255.0) ** (1.0 / gamma)).astype(np.uint8)
    linear = np.full((CAM.height, CAM.width, 3), 60, np.uint8)
    out = cv2.LUT(linear, curve)
    fr._tone(out, 1.0)
    expected = 255.0 * (92.0 / 255.0) ** (1.0 / gamma)
    assert abs(float(out.mean()) - expected) < 2.5, (out.mean(), expected)
    # One EV more: the patch at 200 clips, the rest follows the curve after the exposure.
    fr = _renderer("early-straight", gamma=gamma, vignetting=0.0, exposure_ev=1.0)
    linear[:40] = 200
    out = cv2.LUT(linear, curve)
    fr._tone(out, 1.0)
    # It meters the curved frame's mean brought back through the curve (of a flat frame: the mean).
    metered = 255.0 * (float(cv2.LUT(linear, curve).mean()) / 255.0) ** gamma
    g = 2.0 * 92.0 / metered
    expected = 255.0 * min(1.0, 60.0 * g / 255.0) ** (1.0 / gamma)
    assert out[:40].min() == 255
    assert abs(float(out[40:].mean()) - expected) < 2.5, (out[40:].mean(), expected)


def _shifted(img: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Reference rolling shutter: every row sampled at x + shift(row), bilinear."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(
        img,
        xx + shift[:, None].astype(np.float32),
        yy,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )


def test_rolling_shutter_strips_follow_the_per_row_shift() -> None:
    fr = _renderer("early-straight")
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.integers(0, 256, (CAM.height, CAM.width, 3), np.uint8), (0, 0), 2)
    rows = np.arange(CAM.height, dtype=np.float64)
    # A skew only (yaw): one shear, exact up to rounding. noise_offset[1] odd: sign +1.
    fx = FrameEffects(blur_x_px=4.0, noise_offset=(3, 1))
    skew = READOUT_OVER_EXPOSURE * 4.0
    want = _shifted(img, skew * (rows / CAM.height - 0.5))
    got = fr._rolling_shutter(img, fx, 1.0)
    assert np.abs(got.astype(int) - want).max() <= 1
    # With a wobble (bumps): strips follow the sine to a few hundredths of a pixel.
    fx = FrameEffects(blur_x_px=4.0, blur_y_px=5.0, noise_offset=(3, 1))
    phase = (3 * 0.6180339887) % 1.0
    wobble = 0.6 * 5.0
    shift = skew * (rows / CAM.height - 0.5) + wobble * np.sin(
        2 * np.pi * (rows / (0.4 * CAM.height) + phase)
    )
    want = _shifted(img, shift)
    got = fr._rolling_shutter(img, fx, 1.0)
    err = np.abs(got.astype(int) - want)
    assert err.mean() < 0.5 and err.max() <= 6
    moved = np.abs(img.astype(int) - want).mean()
    assert moved > 10 * err.mean()  # the shutter did move the frame


def test_far_trifoliates_are_one_polygon_and_near_ones_three() -> None:
    fr = _renderer("soybean-mid")
    leaflets, merged = fr.polys
    assert (leaflets.until_m, merged.from_m) == (SOY_MERGED_FROM_M, SOY_MERGED_FROM_M)
    assert len(leaflets.s) == 3 * len(merged.s)
    reach_l, reach_m = fr.poly_reach
    for s_cam in (5.0, 11.3, 17.0):
        got_l = fr._slice(leaflets.s, leaflets.outer, reach_l, s_cam, leaflets.from_m)
        got_m = fr._slice(merged.s, merged.outer, reach_m, s_cam, merged.from_m)
        ahead_l = np.abs(leaflets.s[got_l[0]] - s_cam)
        ahead_m = np.abs(merged.s[got_m[0]] - s_cam)
        assert len(ahead_l) and len(ahead_m)
        assert ahead_l.max() < SOY_MERGED_FROM_M <= ahead_m.min()
    # A merged outline runs through the tips (u = 0) of three leaflets of its plant.
    tips = (leaflets.pivot + leaflets.delta)[0]  # (N, 3)
    outline = (merged.pivot + merged.delta).transpose(1, 0, 2)  # (N, K, 3)
    for j in range(0, len(merged.s), 997):
        mine = tips[leaflets.s == merged.s[j]]
        d = np.linalg.norm(outline[j][:, None, :] - mine[None, :, :], axis=2)
        assert int((d.min(axis=1) < 1e-5).sum()) == 3


def test_far_shade_levels_merge_beyond_the_band_and_sunlit_ones_stay() -> None:
    fr = _renderer("late-straight")
    pal = fr.palette
    n_shade = len(SHADE_LEVELS)
    colour = np.array([pal.index[("corn_leaf", 2, lvl)] for lvl in range(pal.levels)])
    near = fr._far_shade(colour, np.full(len(colour), FAR_SHADE_BAND))
    far = fr._far_shade(colour, np.full(len(colour), FAR_SHADE_BAND + 1))
    np.testing.assert_array_equal(near, colour)
    want = [pal.index[("corn_leaf", 2, 1)]] * n_shade + colour[n_shade:].tolist()
    np.testing.assert_array_equal(far, want)
