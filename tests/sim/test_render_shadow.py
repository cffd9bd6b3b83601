"""Rows' shadows in the field look: they fall on the side away from the sun, lengthen as
it lowers, soften under overcast and stay put on the ground as the camera moves."""

from __future__ import annotations

import math

import numpy as np

from cropfollow.camera import Camera
from sim.field import generate_field
from sim.render import CameraWorldPose
from sim.render_field import FieldRenderer, direct_sun_share, row_foliage
from sim.scenario import scenario_from_dict

CAM = Camera.default()


def _field(base: str, **lighting):
    sc = scenario_from_dict(
        {
            "base": base,
            "rows": {"row_length_m": 20.0},
            "lighting": {"overcast": 0.0, **lighting},
            "camera": {"noise_std": 0.0},
            "render": {"look": "field", "jpeg_quality": 0, "gamma_jitter": 0.0},
        }
    )
    return generate_field(sc)


def test_a_rows_shadow_falls_away_from_the_sun_and_lengthens_as_it_lowers() -> None:
    foliage = row_foliage(_field("early-straight"))
    n = np.linspace(-3.0, 3.0, 601)
    row = np.array([0.0])  # one row alone
    lengths = []
    for el in (40.0, 20.0, 10.0):
        # Sun square across the rows from the left (+n): the shadow lies to the right.
        share = direct_sun_share(n, row, foliage, el, 0.5 * math.pi, repeat_rows=False)
        shaded = n[share < 0.8]
        assert len(shaded) and shaded.max() <= foliage.leaf_edges_m[-1] + 0.02
        lengths.append(-shaded.min())
        # From the right instead: the mirror image.
        mirror = direct_sun_share(n, row, foliage, el, -0.5 * math.pi, repeat_rows=False)
        np.testing.assert_allclose(mirror, share[::-1], atol=1e-9)
    assert lengths[0] < lengths[1] < lengths[2], lengths
    # About plant height / tan(elevation) (the rows' foliage: its top, less where it thins).
    for el, length in zip((40.0, 20.0, 10.0), lengths, strict=True):
        expect = foliage.top_m / math.tan(math.radians(el))
        assert 0.5 * expect < length < 1.3 * expect, (el, length, expect)
    # Down the row (azimuth 0) no row stands between the lane's middle and the sun.
    share = direct_sun_share(
        np.array([0.38]), np.array([0.0, 0.76]), foliage, 10.0, 0.0, repeat_rows=False
    )
    assert share[0] > 0.99


def test_in_the_lane_the_sun_side_rows_shadow_lies_away_from_the_sun_and_overcast_softens_it() -> (
    None
):
    # Early corn (0.38 m), sun 45° up from the left (azimuth 80°): the left row's shadow
    # (about 0.4 m long) lies on the lane's left part, right of the row; the right row's
    # own shadow falls outside the lane, so the lane's right part is in the sun.
    lighting = {"sun_elevation_deg": 45.0, "sun_azimuth_deg": 80.0}
    fr = FieldRenderer(_field("early-straight", **lighting), CAM)
    field = fr.field
    s = 8.0
    x0, y0, h = (float(v) for v in field.centre.at(s))
    profile, n0, dn, _ = fr._row_shadow(s, x0, y0, h)
    factor = profile[0].astype(float)
    left = field.row_offset_at(field.left_row, s)
    right = field.row_offset_at(field.right_row, s)

    def at(n: float) -> float:
        return float(factor[round((n - n0) / dn)])

    in_shadow = np.mean([at(left - d) for d in (0.12, 0.16, 0.2)])
    in_sun = np.mean([at(right + d) for d in (0.12, 0.16, 0.2)])
    assert in_shadow < 0.8 * in_sun, (in_shadow, in_sun)
    dull = FieldRenderer(_field("early-straight", **lighting, overcast=0.8), CAM)
    got = dull._row_shadow(s, x0, y0, h)
    flat = got[0][0].astype(float) if got is not None else np.full_like(factor, 64.0)
    assert np.ptp(flat) < 0.5 * np.ptp(factor)


def test_row_shadows_stay_put_on_the_ground_as_the_camera_moves() -> None:
    fr = FieldRenderer(_field("early-straight", sun_elevation_deg=12.0, sun_azimuth_deg=70.0), CAM)
    sc = fr.field.scenario
    pitch = math.radians(sc.camera.pitch_deg)
    # Ground points in the lane, 1–3 m ahead of the first pose.
    x, y, _ = (float(v) for v in fr.field.centre.at(6.0))
    gx, gy = np.meshgrid(np.linspace(x + 1.0, x + 3.0, 9), np.linspace(y - 0.25, y + 0.25, 7))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    ratios = []
    for dx, dy in ((0.0, 0.0), (0.4, 0.12)):
        pose = CameraWorldPose(x + dx, y + dy, sc.camera.height_m, 0.0, pitch)
        fr.glare_on = False
        fr.row_shadows_on = False
        off = fr.render(pose).astype(float)
        fr.row_shadows_on = True
        on = fr.render(pose).astype(float)
        r = pose.camera_from_world()
        p = (CAM.K @ (r @ (ground - [pose.x_m, pose.y_m, pose.z_m]).T)).T
        u, v = np.rint(p[:, 0] / p[:, 2]).astype(int), np.rint(p[:, 1] / p[:, 2]).astype(int)
        ok = (u >= 0) & (u < CAM.width) & (v >= 0) & (v < CAM.height)
        assert ok.all()
        ratio = (on[v, u].mean(axis=1) + 1) / (off[v, u].mean(axis=1) + 1)
        ratios.append(ratio)
    a, b = ratios
    ground_px = (np.abs(a - 1) > 0.03) & (np.abs(b - 1) > 0.03)  # not behind a plant
    assert ground_px.sum() > 20
    assert np.ptp(a[ground_px]) > 0.15  # the shadow varies across the lane
    assert np.median(np.abs(a - b)[ground_px]) < 0.05
