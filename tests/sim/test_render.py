"""The renderer: determinism, what changes with stage, light and effects, and agreement with labels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cropfollow.camera import Camera
from cropfollow.rows import label_from_annotation
from sim.field import generate_field
from sim.render import FrameEffects, LensLeaf, Renderer, render
from sim.scenario import load_scenario, scenario_from_dict
from sim.world import SimWorld, pose_in_lane

CAM = Camera.default()


def _frame(
    name: str,
    overrides: dict | None = None,
    effects: FrameEffects | None = None,
    ratio: float = 0.5,
    heading: float = 0.0,
) -> np.ndarray:
    data = {"base": name, "rows": {"row_length_m": 25.0}}
    for k, v in (overrides or {}).items():
        data.setdefault(k, {}).update(v)
    field = generate_field(scenario_from_dict(data))
    return Renderer(field, CAM).render(pose_in_lane(field, 10.0, ratio, heading), effects)


def test_frame_shape_and_determinism() -> None:
    a = _frame("late-straight")
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, _frame("late-straight"))
    field = generate_field(load_scenario("early-straight"))
    pose = pose_in_lane(field, 5.0, 0.5, 0.0)
    np.testing.assert_array_equal(render(CAM, pose, field), Renderer(field, CAM).render(pose))
    assert not np.array_equal(a, _frame("late-straight", ratio=0.4))


def test_sky_shows_early_and_is_hidden_late() -> None:
    early = _frame("early-straight").astype(float)
    late = _frame("late-straight").astype(float)
    top_early, top_late = early[:25], late[:25]
    # Early: blue sky at the top (B > R, bright). Late: green canopy (G > B) and darker.
    assert top_early[..., 0].mean() > top_early[..., 2].mean() + 20
    assert top_early.mean() > 150
    assert top_late[..., 1].mean() > top_late[..., 0].mean()
    assert top_late.mean() < top_early.mean() - 60
    assert late.mean() < early.mean()


def test_lighting_changes_brightness() -> None:
    bright = _frame("early-straight", {"lighting": {"sun_elevation_deg": 60.0, "overcast": 0.0}})
    dull = _frame("early-straight", {"lighting": {"sun_elevation_deg": 8.0, "overcast": 1.0}})
    dark = _frame("late-straight", {"lighting": {"canopy_darkness": 1.0}})
    light = _frame("late-straight", {"lighting": {"canopy_darkness": 0.0}})
    assert bright.mean() > dull.mean() * 1.15
    assert light.mean() > dark.mean() * 1.3


def test_effects_blur_noise_exposure_and_lens_leaf() -> None:
    quiet = {"camera": {"noise_std": 0.0}}
    sharp = _frame("early-straight", quiet).astype(float)
    blurred = _frame("early-straight", quiet, FrameEffects(blur_x_px=9.0)).astype(float)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.6 * np.abs(np.diff(sharp, axis=1)).mean()
    noisy = _frame("early-straight", {"camera": {"noise_std": 12.0}}).astype(float)
    assert np.abs(np.diff(noisy, axis=1)).mean() > 1.5 * np.abs(np.diff(sharp, axis=1)).mean()
    brighter = _frame("early-straight", quiet, FrameEffects(gain=1.3)).astype(float)
    assert brighter.mean() > sharp.mean() * 1.15
    leaf = LensLeaf(cx=0.5, cy=0.5, angle_deg=20, length=1.0, width=0.4, opacity=0.95)
    covered = _frame("early-straight", quiet, FrameEffects(lens_leaf=leaf)).astype(float)
    centre = (slice(100, 140), slice(140, 180))
    assert covered[centre].mean() < 0.7 * sharp[centre].mean()
    assert covered[centre][..., 1].mean() > covered[centre][..., 2].mean()  # green-dark


@pytest.mark.parametrize("look", ["classic", "field"])
def test_annotated_rows_run_along_the_rendered_plants(look: str) -> None:
    # The label's row lines must lie on the plants in the picture and the lane between them
    # must be soil: the renderer and the ground truth agree on where the rows are.
    sc = scenario_from_dict(
        {
            "base": "early-straight",
            "rows": {"row_length_m": 25.0},
            "camera": {"noise_std": 0.0},
            "gaps": {"rate_per_m": 0.0},
            "render": {"look": look, "white_balance_jitter": 0.0},
        }
    )
    world = SimWorld(sc, render_frames=False)
    for ratio, heading in ((0.5, 0.0), (0.35, 12.0), (0.65, -15.0)):
        pose = pose_in_lane(world.field, 8.0, ratio, heading)
        frame = (
            world.renderer.render(pose)
            if world.renderer
            else Renderer(world.field, CAM).render(pose)
        )
        truth = world.truth(pose)
        assert truth.distance_ratio == pytest.approx(ratio, abs=0.03)
        assert truth.heading_deg == pytest.approx(heading, abs=1.0)
        ann = truth.annotation
        green = frame[..., 1].astype(int) > frame[..., 2].astype(int) + 15
        green = cv2.dilate(green.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # within 2 px

        def share_green(p, q, green=green) -> float:
            t = np.linspace(0.0, 0.6, 60)  # the near part of each line, from the image edge
            xs = np.clip(np.rint(p[0] + t * (q[0] - p[0])).astype(int), 0, 319)
            ys = np.clip(np.rint(p[1] + t * (q[1] - p[1])).astype(int), 0, 239)
            return float(green[ys, xs].mean())

        # The lane's centre line on the ground 0.8–2.5 m ahead, projected independently.
        f = world.field
        s_ahead = 8.0 + np.linspace(0.8, 2.5, 60)
        mid = 0.5 * (f.row_offset(f.left_row, s_ahead) + f.row_offset(f.right_row, s_ahead))
        x, y, h = f.centre.at(s_ahead)
        ground = np.column_stack([x - mid * np.sin(h), y + mid * np.cos(h), np.zeros_like(x)])
        cam_pts = (ground - [pose.x_m, pose.y_m, pose.z_m]) @ pose.camera_from_world().T
        px = np.rint(CAM.project(cam_pts)).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < 320) & (px[:, 1] >= 0) & (px[:, 1] < 240)
        lane = float(green[px[inside, 1], px[inside, 0]].mean())
        rows = 0.5 * (share_green(*ann.left_row) + share_green(*ann.right_row))
        assert inside.sum() > 20
        # The field look's tapering blades cover less of the row line than capsules do.
        least = 0.25 if look == "classic" else 0.15
        assert rows > least and rows > lane + least, (ratio, heading, rows, lane)


def test_labels_from_annotations_match_pose_labels() -> None:
    # Issue 3: labels recovered from the generated annotations match the simulator's own.
    for name in ("early-straight", "late-straight", "late-curved", "bumpy", "soybean-mid"):
        world = SimWorld(
            scenario_from_dict({"base": name, "rows": {"row_length_m": 25.0}}), render_frames=False
        )
        rng = np.random.default_rng(1)
        for _ in range(10):
            pose = pose_in_lane(
                world.field,
                float(rng.uniform(2, 20)),
                float(rng.uniform(0.15, 0.85)),
                float(rng.uniform(-30, 30)),
                float(rng.normal(0, 3)),
            )
            truth = world.truth(pose)
            label = label_from_annotation(truth.annotation.to_dict(), CAM)
            assert label.heading_deg == pytest.approx(truth.heading_deg, abs=0.05)
            assert label.distance_ratio == pytest.approx(truth.distance_ratio, abs=0.002)
            assert label.roll_deg == pytest.approx(truth.roll_deg, abs=0.05)
            assert label.pitch_deg == pytest.approx(truth.pitch_deg, abs=0.05)
            assert (truth.annotation.horizon is None) == world.scenario.canopy_closed


def test_sun_azimuth_lights_the_leaves_that_face_it() -> None:
    def balance(azimuth: float) -> float:
        light = {"sun_azimuth_deg": azimuth, "overcast": 0.0, "sun_elevation_deg": 40.0}
        img = _frame("early-straight", {"lighting": light, "camera": {"noise_std": 0.0}}).astype(
            float
        )
        return float(img[:, :160].mean() - img[:, 160:].mean())

    # Sun from the left: the right row's leaves, reaching left into the lane, face it.
    assert balance(90.0) < balance(-90.0) - 5.0


# sha256 of two frames per scenario (with gain, blur, noise and a lens leaf) rendered by the
# classic look before the field look existed: the default output must not move by a bit.
CLASSIC_SHA256 = {
    "early-straight": "465def52beb6c78f5952155749c71fc9f213d0a8aa23aaee6035a27ce3d113b2",
    "late-straight": "5ef64543d6dc61dea7a3423b1c4404a2097f9480ecf1c98d3920c10bae25215e",
    "soybean-mid": "55823b6f3b9b340c54ee94bfd892dd1057d55a84214ab873388f5735738b6aca",
    "late-weeds-occlusion": "16711b04ea8ba3915a401309d77d87e11282382e1fd965a0cdd33355ed1ee402",
}


@pytest.mark.parametrize("name", sorted(CLASSIC_SHA256))
def test_classic_look_is_byte_identical_to_before(name: str) -> None:
    import hashlib

    field = generate_field(scenario_from_dict({"base": name, "rows": {"row_length_m": 25.0}}))
    assert field.scenario.render.look == "classic"  # the default
    renderer = Renderer(field, CAM)
    digest = hashlib.sha256()
    leaf = LensLeaf(0.3, 0.2, 10, 0.5, 0.2, 0.8)
    for i, (heading, ratio) in enumerate(((0.0, 0.5), (20.0, 0.35))):
        fx = FrameEffects(
            gain=1.1, blur_x_px=3.0, noise_offset=(31 * i, 17 * i), lens_leaf=leaf if i else None
        )
        digest.update(renderer.render(pose_in_lane(field, 10.0, ratio, heading), fx).tobytes())
    assert digest.hexdigest() == CLASSIC_SHA256[name]


def _field_frame(
    name: str, render: dict | None = None, effects: FrameEffects | None = None, **kw
) -> np.ndarray:
    overrides = dict(kw.pop("overrides", {}))
    overrides["render"] = {"look": "field", **(render or {})}
    return _frame(name, overrides, effects, **kw)


def test_field_look_is_deterministic_textured_and_not_classic() -> None:
    from sim.render_field import laplacian_std

    for name in ("late-straight", "early-straight", "soybean-mid"):
        field_look = _field_frame(name)
        assert field_look.shape == (240, 320, 3) and field_look.dtype == np.uint8
        np.testing.assert_array_equal(field_look, _field_frame(name))
        classic = _frame(name)
        assert not np.array_equal(field_look, classic)
        assert laplacian_std(field_look) > laplacian_std(classic), name
    # late-season corn in the field look has several times the classic look's texture
    late = laplacian_std(_field_frame("late-straight"))
    assert 35.0 < late < 75.0 and late > 2.5 * laplacian_std(_frame("late-straight"))


def test_field_look_sunflecks_clip_in_sun_and_not_under_cloud() -> None:
    quiet = {"camera": {"noise_std": 0.0}}
    sun = {**quiet, "lighting": {"overcast": 0.0, "sun_elevation_deg": 60.0}}
    cloud = {**quiet, "lighting": {"overcast": 1.0, "sun_elevation_deg": 60.0}}
    sunny = _field_frame("late-straight", {"jpeg_quality": 0}, overrides=sun)
    dull = _field_frame("late-straight", {"jpeg_quality": 0}, overrides=cloud)
    clipped_sun = float((sunny.max(axis=2) >= 250).mean())
    clipped_cloud = float((dull.max(axis=2) >= 250).mean())
    assert clipped_sun > 0.01 and clipped_sun > 3 * clipped_cloud, (clipped_sun, clipped_cloud)


def test_field_look_camera_parameters_do_what_they_say() -> None:
    fixed = {"exposure_ev_jitter": 0.0, "gamma_jitter": 0.0, "white_balance_jitter": 0.0}
    quiet = {"camera": {"noise_std": 0.0}}

    def frame(**render) -> np.ndarray:
        return _field_frame(
            "early-straight", {**fixed, "jpeg_quality": 0, **render}, overrides=quiet
        ).astype(float)

    assert frame(exposure_ev=1.0).mean() > 1.3 * frame(exposure_ev=-1.0).mean()
    flat, vignetted = frame(vignetting=0.0), frame(vignetting=0.8)
    corner = (slice(0, 40), slice(0, 50))
    centre = (slice(100, 140), slice(135, 185))
    ratio_flat = flat[corner].mean() / flat[centre].mean()
    assert vignetted[corner].mean() / vignetted[centre].mean() < 0.8 * ratio_flat
    assert frame(gamma=1.6).mean() > frame(gamma=1.0).mean() + 10
    jpeg = _field_frame("early-straight", {**fixed, "jpeg_quality": 20}, overrides=quiet).astype(
        float
    )
    assert 0.5 < np.abs(jpeg - flat).mean() < 20
    still = frame()
    shaken = _field_frame(
        "early-straight",
        {**fixed, "jpeg_quality": 0, "rolling_shutter": 3.0},
        FrameEffects(blur_y_px=1.0, blur_x_px=1.0, noise_offset=(0, 1)),
        overrides=quiet,
    ).astype(float)
    no_shutter = _field_frame(
        "early-straight",
        {**fixed, "jpeg_quality": 0, "rolling_shutter": 0.0},
        FrameEffects(blur_y_px=1.0, blur_x_px=1.0, noise_offset=(0, 1)),
        overrides=quiet,
    ).astype(float)
    assert np.abs(shaken - no_shutter).mean() > 2.0
    assert still.shape == shaken.shape


def test_field_look_skyline_stays_put_as_the_camera_yaws() -> None:
    # World-fixed silhouettes: turning the camera left by Δ moves the sky right by ≈ fx·tan Δ.
    render = {"jpeg_quality": 0, "vignetting": 0.0, "skyline": 2.0}
    quiet = {"camera": {"noise_std": 0.0, "pitch_deg": 0.0}}
    a = _field_frame("early-straight", render, overrides=quiet, heading=0.0)
    b = _field_frame("early-straight", render, overrides=quiet, heading=6.0)
    # Rows 2–8 above the horizon (row cy for a level camera): tree tops and roofs.
    rows = slice(round(CAM.cy) - 8, round(CAM.cy) - 2)
    band_a = a[rows, 100:220].astype(float).mean(axis=(0, 2))
    band_b = b[rows].astype(float).mean(axis=(0, 2))
    errors = [np.abs(band_b[100 + k : 220 + k] - band_a).mean() for k in range(0, 30)]
    expected = CAM.fx * np.tan(np.radians(6.0))
    assert abs(int(np.argmin(errors)) - expected) <= 3, (np.argmin(errors), expected)
    assert np.std(band_a) > 3.0  # there is a skyline to follow


def test_field_look_sky_shows_early_and_canopy_closes_late() -> None:
    early = _field_frame("early-straight").astype(float)
    late = _field_frame("late-straight").astype(float)
    assert early[:25, ..., 0].mean() > early[:25, ..., 2].mean() + 10  # blue sky on top
    assert late[:40, ..., 1].mean() > late[:40, ..., 0].mean()  # green overhead


def test_field_look_culling_and_lod_reach_draw_what_the_rules_say() -> None:
    from dataclasses import replace

    # Culling by bounding sphere only skips what could not show: with spheres so large that
    # nothing is culled, every frame is the same, turned or off-centre.
    sc = scenario_from_dict(
        {"base": "soybean-mid", "rows": {"row_length_m": 25.0}, "render": {"look": "field"}}
    )
    field = generate_field(sc)
    culled = Renderer(field, CAM)
    uncut = Renderer(field, CAM)
    look = uncut._look
    look.polys = [replace(p, radius=np.full_like(p.radius, 1e6)) for p in look.polys]
    for ratio, heading in ((0.5, 0.0), (0.3, 35.0), (0.7, -40.0)):
        pose = pose_in_lane(field, 10.0, ratio, heading)
        np.testing.assert_array_equal(culled.render(pose), uncut.render(pose))
    # The precomputed reach draws exactly the primitives the LOD rule draws, rank < share,
    # under an open canopy and a closed one (where outer rows get a smaller share).
    late = Renderer(generate_field(replace(load_scenario("late-straight"), render=sc.render)), CAM)
    rng = np.random.default_rng(3)
    rank = rng.random(20000).astype(np.float32)
    outer = rng.random(20000) < 0.5
    ahead = rng.uniform(0.0, 14.0, 20000)
    for fr, closed in ((culled._look, False), (late._look, True)):
        by_rule = rank < fr._share(ahead, outer)
        by_reach = ahead < fr._reach(rank, outer)
        assert fr.closed == closed and by_rule.any() and not by_rule.all()
        np.testing.assert_array_equal(by_rule, by_reach)


@pytest.mark.parametrize("look", ["classic", "field"])
@pytest.mark.parametrize("size", [(513, 300), (640, 480)])
def test_frames_larger_than_the_noise_tile_get_noise(look: str, size: tuple[int, int]) -> None:
    # frames wider than the 512x384 tile used to divide by zero (513) or go without noise
    w, h = size
    cam = Camera(fx=0.45 * w, fy=0.45 * w, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    sc = scenario_from_dict(
        {"base": "late-straight", "rows": {"row_length_m": 12.0}, "render": {"look": look}}
    )
    field = generate_field(sc)
    quiet = scenario_from_dict(
        {
            "base": "late-straight",
            "rows": {"row_length_m": 12.0},
            "render": {"look": look},
            "camera": {"noise_std": 0.0},
        }
    )
    pose = pose_in_lane(field, 5.0, 0.5, 0.0)
    a = Renderer(field, cam).render(pose, FrameEffects(noise_offset=(3, 5)))
    b = Renderer(field, cam).render(pose, FrameEffects(noise_offset=(40, 17)))
    c = Renderer(generate_field(quiet), cam).render(pose, FrameEffects(noise_offset=(3, 5)))
    assert a.shape == (h, w, 3)
    assert not np.array_equal(a, b)  # the noise moved with its offset
    diff = a.astype(np.int16) - c.astype(np.int16)
    assert 1.0 < float(diff.std()) < 10.0  # noise of about the scenario's std, not none
