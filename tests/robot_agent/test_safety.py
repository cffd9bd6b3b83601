"""Safety: every transition, its reasons, the latches and what clears them."""

from __future__ import annotations

import math

import pytest

from robot_agent.safety import (
    BLIND_HELP_AFTER_LINE_M,
    BLIND_HELP_AFTER_M,
    BLIND_LINE_SPEED_SCALE,
    BLIND_SPEED_SCALE,
    ESTOP,
    HELP,
    NOMINAL,
    ONE_ROW_HELP_AFTER_M,
    ONE_ROW_SPEED_SCALE,
    SLOW,
    STOP,
    Safety,
    SafetyConfig,
)

DT = 0.05


def _feed(
    safety: Safety,
    t0: float,
    t1: float,
    *,
    frames=True,
    perception=True,
    imu=True,
    odo=True,
    heading=0.0,
    sigma=1.0,
    gated=False,
    frozen=False,
    speed=0.6,
    unseen=None,
    unsure=None,
    measured=False,
):
    t = t0
    decision = None
    k = 0
    while t < t1 - 1e-9:
        t += DT
        k += 1
        if frames:
            safety.observe_frame(t, b"same" if frozen else k.to_bytes(4, "little"))
        if perception:
            rows = unseen(k) if callable(unseen) else unseen
            doubt = (unsure(k) if callable(unsure) else unsure) or ()
            safety.observe_perception(
                t,
                heading,
                0.5,
                sigma,
                0.03,
                gated=gated,
                rows_unseen=rows,
                rows_unsure=doubt,
                measured=measured(k) if callable(measured) else measured,
            )
        if imu:
            safety.observe_imu(t)
        if odo:
            safety.observe_odometry(t, speed)
        decision = safety.check(t)
    return t, decision


def test_nominal_when_everything_arrives() -> None:
    s = Safety()
    _, d = _feed(s, 0.0, 3.0)
    assert d.state == NOMINAL and d.speed_scale == 1.0 and d.may_drive and not s.events


def test_late_perception_slows_then_stops_then_recovers() -> None:
    s = Safety()
    t, _ = _feed(s, 0.0, 1.0)
    t, d = _feed(s, t, t + 0.5, perception=False)
    assert d.state == SLOW and d.speed_scale == 0.5 and "perception late" in d.reasons[0]
    t, d = _feed(s, t, t + 0.7, perception=False)
    assert d.state == STOP and not d.may_drive and "perception stale" in d.reasons[0]
    t, d = _feed(s, t, t + 0.2)
    assert d.state == NOMINAL  # a sensor that comes back clears a STOP by itself
    assert [e.state for e in s.events] == [SLOW, STOP, NOMINAL]


def test_camera_disconnected_and_frozen() -> None:
    s = Safety()
    t, _ = _feed(s, 0.0, 1.0)
    t, d = _feed(s, t, t + 0.6, frames=False)
    assert d.state == STOP and any("camera disconnected" in r for r in d.reasons)
    s2 = Safety()
    t, d = _feed(s2, 0.0, 1.0, frozen=True)
    assert d.state == STOP and any("camera frozen" in r for r in d.reasons)


def test_imu_and_encoder_timeouts_and_the_no_imu_variant() -> None:
    s = Safety()
    t, _ = _feed(s, 0.0, 1.0)
    _, d = _feed(s, t, t + 0.3, imu=False)
    assert d.state == STOP and "IMU silent" in d.reasons[0]
    s = Safety(SafetyConfig(use_imu=False))
    _, d = _feed(s, 0.0, 1.0, imu=False)
    assert d.state == NOMINAL  # w/o IMU the gyro is not watched
    _, d = _feed(s, 1.0, 1.5, odo=False)
    assert d.state == STOP and "encoders silent" in d.reasons[0]


def test_invalid_outputs_are_refused_and_count_as_stale() -> None:
    s = Safety()
    assert s.observe_perception(0.0, math.nan, 0.5) == "perception output is NaN or infinite"
    assert "beyond" in s.observe_perception(0.0, 75.0, 0.5)
    assert "outside" in s.observe_perception(0.0, 0.0, 1.7)
    assert s.observe_perception(0.0, 5.0, 0.4, 2.0, 0.03) is None


def test_unhealthy_perception_asks_for_help_and_stays_latched() -> None:
    s = Safety()
    t, _ = _feed(s, 0.0, 2.5)
    t, d = _feed(s, t, t + 1.0, sigma=20.0)  # 1 s of uncertain results: not yet
    assert d.state == NOMINAL
    t, d = _feed(s, t, t + 1.5, sigma=20.0)
    assert d.state == HELP and "perception unhealthy" in d.reasons[0] and not d.may_drive
    t, d = _feed(s, t, t + 3.0)  # healthy again: still waiting for a person
    assert d.state == HELP
    assert s.reset(t).state == NOMINAL
    t, d = _feed(s, t, t + 3.0, gated=True)  # the estimator rejecting everything is unhealthy too
    assert d.state == HELP


def test_estop_latches_over_everything_until_reset() -> None:
    s = Safety()
    t, _ = _feed(s, 0.0, 1.0)
    d = s.estop(t, "operator e-stop from tablet")
    assert d.state == ESTOP and d.reasons == ("operator e-stop from tablet",) and d.speed_scale == 0
    t, d = _feed(s, t, t + 5.0)
    assert d.state == ESTOP
    assert s.reset(t).state == NOMINAL
    assert [e.state for e in s.events] == [ESTOP, NOMINAL]


def test_a_row_not_seen_slows_then_asks_for_help_with_the_row_and_distance() -> None:
    s = Safety()
    t, d = _feed(s, 0.0, 2.0, unseen=())  # both rows seen: 1.2 m driven, nominal
    assert d.state == NOMINAL and abs(s.odometer_m - 1.2) < 0.05
    t, d = _feed(s, t, t + 1.0, unseen=("left",))  # 0.6 m without the left row: lost
    assert d.state == SLOW and d.speed_scale == BLIND_SPEED_SCALE == 0.5
    assert d.reasons[0].startswith("cannot see the left row (") and "so far" in d.reasons[0]
    assert 0.0 < s.blind_m()["left"] < 1.0 and "right" not in s.blind_m()
    # the robot drives on at half speed: 3 m take a while longer
    t, d = _feed(s, t, t + 8.0, unseen=("left",), speed=0.3)
    assert d.state == HELP and not d.may_drive
    assert d.reasons[0].startswith(f"cannot see the left row for {BLIND_HELP_AFTER_M:.1f} m")
    helped = next(e for e in s.events if e.state == HELP)
    assert helped.previous == SLOW
    # a help request stays latched, whatever the camera sees next
    t, d = _feed(s, t, t + 3.0, unseen=())
    assert d.state == HELP
    assert s.reset(t).state == NOMINAL and s.blind_m() == {}


def test_a_longer_coast_drives_on_through_5_m_at_its_own_speed() -> None:
    s = Safety(SafetyConfig(blind_help_after_m=5.5, blind_speed_scale=0.8))
    t, _ = _feed(s, 0.0, 2.0, unseen=())
    t, d = _feed(s, t, t + 1.0, unseen=("left",))
    assert d.state == SLOW and d.speed_scale == 0.8
    t, d = _feed(s, t, t + 9.0, unseen=("left",), speed=0.48)  # 4.3 m more: still coasting
    assert d.state == SLOW and 4.0 < s.blind_m()["left"] < 5.5
    t, d = _feed(s, t, t + 2.0, unseen=("left",), speed=0.48)
    assert d.state == HELP and d.reasons[0].startswith("cannot see the left row for 5.5 m")


def test_a_coast_from_the_lane_line_goes_on_for_its_own_distance_and_speed() -> None:
    """The default config: a stretch whose coast began from the row memory's lane line may
    go BLIND_HELP_AFTER_LINE_M at BLIND_LINE_SPEED_SCALE; the next stretch, told nothing,
    asks after BLIND_HELP_AFTER_M again."""
    s = Safety()
    t, _ = _feed(s, 0.0, 2.0, unseen=())
    s.coast_from_line(True)  # no row lost yet: nothing to apply it to
    t, d = _feed(s, t, t + 1.0, unseen=("left",))
    assert d.speed_scale == BLIND_SPEED_SCALE
    s.coast_from_line(True)  # the agent, as it rewinds at the loss
    t, d = _feed(s, t, t + 0.1, unseen=("left",))
    assert d.state == SLOW and d.speed_scale == BLIND_LINE_SPEED_SCALE
    t, d = _feed(s, t, t + 8.0, unseen=("left",), speed=0.48)  # past 2 m: still coasting
    assert d.state == SLOW and BLIND_HELP_AFTER_M < s.coast_m() < BLIND_HELP_AFTER_LINE_M
    t, d = _feed(s, t, t + 4.0, unseen=("left",), speed=0.48)
    assert d.state == HELP
    assert d.reasons[0].startswith(f"cannot see the left row for {BLIND_HELP_AFTER_LINE_M:.1f} m")
    s.reset(t)  # a person moved it: the next stretch starts without the line
    t, _ = _feed(s, t, t + 2.0, unseen=())
    t, d = _feed(s, t, t + 1.0, unseen=("right",))
    assert d.speed_scale == BLIND_SPEED_SCALE
    t, d = _feed(s, t, t + 8.0, unseen=("right",), speed=0.3)
    assert d.state == HELP
    assert d.reasons[0].startswith(f"cannot see the right row for {BLIND_HELP_AFTER_M:.1f} m")


def test_following_one_row_drives_on_slower_and_asks_only_after_its_own_distance() -> None:
    """The agent fuses results that see the right row only: the left row is lost (slower,
    named), but there is no coast, so no help after 2 m; after ONE_ROW_HELP_AFTER_M of the
    left row missing it asks. When the right row goes too (nothing fused), the coast counts
    from the last fused result, and asks after BLIND_HELP_AFTER_M of it."""
    s = Safety()
    t, _ = _feed(s, 0.0, 2.0, unseen=(), measured=True)
    t, d = _feed(s, t, t + 1.0, unseen=("left",), measured=True)
    assert d.state == SLOW and d.speed_scale == ONE_ROW_SPEED_SCALE
    assert d.reasons[0].startswith("cannot see the left row (")
    assert d.reasons[0].endswith("following the right row alone")
    t, d = _feed(s, t, t + 12.0, unseen=("left",), measured=True, speed=0.48)  # 5.8 m more
    assert d.state == SLOW and s.blind_m()["left"] > BLIND_HELP_AFTER_LINE_M
    assert s.coast_m() < 0.05  # the estimate is measured: nothing coasted
    t, d = _feed(s, t, t + 3.0, unseen=("left", "right"), speed=0.48)  # 1.4 m of neither
    assert d.state == SLOW and "coasting on odometry" in d.reasons[0]
    assert d.speed_scale == BLIND_SPEED_SCALE and 1.0 < s.coast_m() < BLIND_HELP_AFTER_M
    t, d = _feed(s, t, t + 2.0, unseen=("left", "right"), speed=0.48)
    assert d.state == HELP
    assert d.reasons[0].startswith(f"cannot see the left and right rows for {BLIND_HELP_AFTER_M}")
    s.reset(t)
    t, _ = _feed(s, t, t + 2.0, unseen=(), measured=True)
    t, d = _feed(s, t, t + 40.0, unseen=("right",), measured=True, speed=0.48)  # 19.2 m
    assert d.state == SLOW and s.blind_m()["right"] < ONE_ROW_HELP_AFTER_M
    t, d = _feed(s, t, t + 4.0, unseen=("right",), measured=True, speed=0.48)
    assert d.state == HELP
    assert d.reasons[0].startswith(f"cannot see the right row for {ONE_ROW_HELP_AFTER_M:.1f} m")


def test_one_rows_gap_running_into_the_others_is_one_coast() -> None:
    # gaps-5m's overlapping gaps: the left row missing, then the right one before the left is
    # back; nothing is fused in between, so the coast counts from the first loss
    s = Safety(SafetyConfig(blind_help_after_m=5.5, blind_speed_scale=0.8))
    t, _ = _feed(s, 0.0, 2.0, unseen=())
    t, d = _feed(s, t, t + 7.0, unseen=("left",), speed=0.48)  # about 3.4 m without the left
    assert d.state == SLOW and 3.0 < s.coast_m() < 4.0
    t, d = _feed(s, t, t + 1.0, unseen=("left", "right"), speed=0.48)
    t, d = _feed(s, t, t + 4.0, unseen=("right",), speed=0.48)  # the left row is back
    assert "left" not in s.blind_m() and s.blind_m()["right"] < 3.0  # the right's own gap
    assert d.state == HELP  # but 5.5 m of coasting in all
    assert d.reasons[0].startswith("cannot see the left and right rows for 5.5 m"), d.reasons
    assert s.reset(t).state == NOMINAL and s.coast_m() == 0.0


def test_rows_seen_between_two_gaps_start_a_new_coast() -> None:
    s = Safety(SafetyConfig(blind_help_after_m=5.5, blind_speed_scale=0.8))
    t, _ = _feed(s, 0.0, 2.0, unseen=())
    t, d = _feed(s, t, t + 8.0, unseen=("left",), speed=0.48)  # 3.8 m without the left row
    t, d = _feed(s, t, t + 3.0, unseen=())  # both rows back: fused again
    assert d.state == NOMINAL and s.coast_m() == 0.0
    t, d = _feed(s, t, t + 8.0, unseen=("right",), speed=0.48)  # another 3.8 m gap
    assert d.state == SLOW and 3.0 < s.coast_m() < 4.5
    assert d.reasons[0].startswith("cannot see the right row (")


def test_a_late_perception_result_slows_to_half_even_while_coasting() -> None:
    s = Safety(SafetyConfig(blind_speed_scale=0.8))
    t, _ = _feed(s, 0.0, 2.0, unseen=())
    t, d = _feed(s, t, t + 1.0, unseen=("left",))
    assert d.speed_scale == 0.8
    # no result for 0.5 s on top of the unseen row: the slower of both
    t, d = _feed(s, t, t + 0.5, perception=False)
    assert d.state == SLOW and d.speed_scale == 0.5
    assert any("perception late" in r for r in d.reasons)


def test_single_missed_frames_and_a_standing_robot_do_not_slow() -> None:
    s = Safety()
    # one result in ten misses the right row (a leaf, a short gap): never lost
    t, d = _feed(s, 0.0, 20.0, unseen=lambda k: ("right",) if k % 10 == 0 else ())
    assert d.state == NOMINAL and not s.events
    # standing still, nothing is driven blind: the distance without the rows does not grow
    t, _ = _feed(s, t, t + 10.0, unseen=("left", "right"), speed=0.0)
    before = s.blind_m()  # lost, counted from the misses of the last metre driven
    t, d = _feed(s, t, t + 10.0, unseen=("left", "right"), speed=0.0)
    assert s.blind_m() == before and all(m <= 1.0 for m in before.values())
    assert d.state != HELP


def test_both_rows_lost_name_both_and_found_again_clears_slow() -> None:
    s = Safety()
    t, _ = _feed(s, 0.0, 1.0, unseen=())
    t, d = _feed(s, t, t + 1.5, unseen=("left", "right"))
    assert d.state == SLOW and "cannot see the left and right rows" in d.reasons[0]
    t, d = _feed(s, t, t + 2.0, unseen=())  # the rows are back within 3 m: drive on
    assert d.state == NOMINAL and s.blind_m() == {}


def test_a_lost_row_seen_on_every_result_for_a_short_run_is_found_again() -> None:
    """By the share alone a lost row is found after 0.75 m of results see it; seen on every
    result for BLIND_FOUND_RUN_M it is found then, and stays found (the gap's misses before
    the run are not judged again). Odd seen frames amid misses are no run."""
    s = Safety()
    t, _ = _feed(s, 0.0, 2.0, unseen=())
    t, d = _feed(s, t, t + 2.0, unseen=("left",), speed=0.3)  # 0.6 m without it: lost
    assert "left" in s.blind_m()
    # every third result sees it: never a run, and the share stays over a quarter
    t, d = _feed(s, t, t + 3.0, unseen=lambda k: () if k % 3 == 0 else ("left",), speed=0.3)
    assert "left" in s.blind_m()
    t, d = _feed(s, t, t + 0.9, unseen=(), speed=0.3)  # 0.27 m seen: not yet
    assert "left" in s.blind_m()
    t, d = _feed(s, t, t + 0.2, unseen=(), speed=0.3)  # past 0.3 m of them: found
    assert s.blind_m() == {} and s.coast_m() == 0.0
    t, d = _feed(s, t, t + 0.5, unseen=(), speed=0.3)
    assert s.blind_m() == {} and d.state == NOMINAL  # not lost again on the old misses
    # by the share alone (the run rule off) the same 0.33 m of seen results leave it lost
    old = Safety(SafetyConfig(blind_found_run_m=0.0))
    t, _ = _feed(old, 0.0, 2.0, unseen=())
    t, _ = _feed(old, t, t + 2.0, unseen=("left",), speed=0.3)
    t, _ = _feed(old, t, t + 1.1, unseen=(), speed=0.3)
    assert "left" in old.blind_m()
    t, _ = _feed(old, t, t + 1.6, unseen=(), speed=0.3)  # 0.81 m in all: found by the share
    assert old.blind_m() == {}
    # a coast from the lane line keeps the share alone: two gaps close together stay one
    # stretch from the line rather than the second starting without it
    line = Safety()
    t, _ = _feed(line, 0.0, 2.0, unseen=())
    t, _ = _feed(line, t, t + 1.0, unseen=("left",), speed=0.48)
    line.coast_from_line(True)
    t, _ = _feed(line, t, t + 2.0, unseen=("left",), speed=0.48)
    t, _ = _feed(line, t, t + 1.1, unseen=(), speed=0.3)
    assert "left" in line.blind_m() and line.coast_m() > 1.0


def test_rows_unseen_must_name_rows_and_none_means_not_measured() -> None:
    s = Safety()
    with pytest.raises(ValueError, match="middle"):
        s.observe_perception(0.0, 0.0, 0.5, 1.0, 0.03, rows_unseen=("middle",))
    _, d = _feed(s, 0.0, 10.0, unseen=None)  # no visibility measured: nothing tracked
    assert d.state == NOMINAL and s.blind_m() == {}


def test_a_result_only_unsure_of_a_row_is_part_of_a_miss() -> None:
    """Three results in five unsure of both rows (a weedy closed canopy): 0.36 of a miss, the
    rows stay found. Three in five unsure and one missed (both rows gone with σ near the
    bar): 0.56, lost. Five in six unsure: 0.5, lost. The same three in five as plain
    misses: lost."""
    both = ("left", "right")

    def every(m: int, n: int):  # type: ignore[no-untyped-def]
        """Both rows for the first m results of every n."""
        return lambda k: both if k % n < m else ()

    def judged(t1: float, unseen, unsure=None):  # type: ignore[no-untyped-def]
        s = Safety()
        _, d = _feed(s, 0.0, t1, unseen=unseen, unsure=unsure)
        return d, s

    d, s = judged(8.0, every(3, 5), every(3, 5))
    assert d.state == NOMINAL and s.blind_m() == {}
    for unseen, unsure in (
        (every(4, 5), every(3, 5)),
        (every(5, 6), every(5, 6)),
        (every(3, 5), None),
    ):
        d, s = judged(3.0, unseen, unsure)
        assert d.state == SLOW and set(s.blind_m()) == set(both)
    with pytest.raises(ValueError, match="among rows_unseen"):
        Safety().observe_perception(0.0, 0.0, 0.5, 1.0, 0.03, rows_unseen=(), rows_unsure=("left",))
