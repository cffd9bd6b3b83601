"""The world on real fields' features: a side-hill drifts the body downhill and the IMU
reports the slope; lodged stalks and tall weeds in the lane are stalk contacts, and the
person clears each one they touched."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.robot import SIDEHILL_CORNERING_STIFFNESS_PER_RAD
from sim.scenario import scenario_from_dict
from sim.world import STALK_CONTACT, SimWorld


def _world(interventions: bool = True, **sections: dict) -> SimWorld:
    data: dict = {"seed": 2, "base": "late-straight", "rows": {"row_length_m": 40.0}}
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    return SimWorld(
        scenario_from_dict(data),
        render_frames=False,
        frame_events=True,
        interventions=interventions,
    )


def _straight_ahead(world: SimWorld, seconds: float) -> list[float]:
    """Drive at 0.6 m/s holding the row's heading (no lateral feedback): the oracle's
    straight line. Returns the IMU's roll at every tick."""
    rolls = []
    for _ in range(round(seconds / world.dt_s)):
        _, _, heading = world.lane_position()
        world.drive.command(0.6, -2.0 * heading)
        world.step()
        rolls.append(world.imu.read().roll_deg)
    return rolls


def test_a_side_hill_drifts_the_body_downhill_and_the_imu_reports_it() -> None:
    still = {"roughness_roll_deg": 0.0, "roughness_pitch_deg": 0.0}
    flat = _world(False, ground=still)
    hill = _world(False, ground={**still, "side_slope_deg": 6.0, "slope_deg": 3.0})
    _straight_ahead(flat, 20.0)
    rolls = _straight_ahead(hill, 20.0)
    _, e_flat, _ = flat.lane_position()
    _, e_hill, _ = hill.lane_position()
    # left side up: downhill is to the right (e −), at v·sin θ / C once up to speed
    speed = 0.6 * (1 - hill.scenario.robot.speed_slip)
    expected = -speed * math.sin(math.radians(6.0)) / SIDEHILL_CORNERING_STIFFNESS_PER_RAD * 20.0
    assert e_hill - e_flat == pytest.approx(expected, rel=0.05)
    # the IMU's attitude is the slope (roll right side down +, pitch nose down +)
    assert np.mean(rolls[50:]) == pytest.approx(6.0, abs=0.15)
    assert hill.imu.read().pitch_deg == pytest.approx(-3.0, abs=1.5)
    assert hill.truth(annotation=False).roll_deg == pytest.approx(6.0)


def test_a_parked_body_does_not_slide() -> None:
    hill = _world(False, ground={"side_slope_deg": 10.0})
    _, e0, _ = hill.lane_position()
    hill.run_for(5.0)
    assert hill.lane_position()[1] == pytest.approx(e0, abs=1e-9)


def _drive_the_lane(world: SimWorld) -> None:
    """Stay on the lane centre with perfect knowledge of the pose."""
    while not world.done:
        _, e, heading = world.lane_position()
        world.drive.command(0.6, -1.5 * e - 2.0 * heading)
        world.step()


@pytest.mark.parametrize(
    "sections",
    [{"crop": {"lodged_per_m": 0.3}}, {"ground": {"weeds_per_m2": 0.3, "weed_height_m": 1.5}}],
    ids=["lodged", "tall-weeds"],
)
def test_lane_obstacles_are_stalk_contacts_and_cleared_once_touched(sections: dict) -> None:
    clear = _world()
    _drive_the_lane(clear)
    assert clear.interventions == []  # the lane alone: no contact
    world = _world(**sections)
    _drive_the_lane(world)
    contacts = [iv for iv in world.interventions if iv.cause == STALK_CONTACT]
    assert len(contacts) >= 2
    ids = world.field.stalk_obstacle_id
    assert ids is not None and world._cleared is not None
    # every contact cleared at least one obstacle, and never the rows' own plants
    cleared = np.unique(ids[world._cleared])
    assert len(cleared) >= len(contacts)
    assert not np.any(world._cleared & (ids < 0))
    # each contact is where an obstacle was
    for iv in contacts:
        near = np.hypot(*(world.field.stalk_xy[ids >= 0] - [iv.x_m, iv.y_m]).T)
        assert near.min() < 0.6
