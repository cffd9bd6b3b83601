"""The stalk-contact check's clearance bound: it may skip a check only when no contact is
possible, so every contact the exact check finds is still found, tick by tick."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scenario import scenario_from_dict
from sim.world import SimWorld


def _world(spacing_m: float, shape: str, interventions: bool) -> SimWorld:
    data = {
        "base": "late-straight",
        "rows": {"row_length_m": 25.0, "shape": shape},
        "crop": {"row_spacing_m": spacing_m},
    }
    if shape != "straight":
        data["rows"]["curve_radius_m"] = 9.0
    return SimWorld(scenario_from_dict(data), render_frames=False, interventions=interventions)


def _swerve(world: SimWorld, rng: np.random.Generator) -> None:
    """Speeds and turns that wander into the rows and out again."""
    _, e, h = world.lane_position()
    world.drive.command(rng.uniform(0.2, 1.2), -1.5 * e - 1.0 * h + rng.normal(0.0, 1.2))


@pytest.mark.parametrize(("spacing_m", "shape"), [(0.45, "straight"), (0.5, "s-curve")])
def test_bounded_check_agrees_with_the_exact_check_every_tick(spacing_m: float, shape: str) -> None:
    world = _world(spacing_m, shape, interventions=False)
    rng = np.random.default_rng(3)
    contacts = skipped = 0
    for _ in range(3000):
        _swerve(world, rng)
        world.step()
        s, _, _ = world.lane_position()
        had_bound = world._contact_bound is not None
        bounded, exact = world._stalk_contact(s), world._stalk_contact_exact(s)
        assert bounded == exact
        contacts += exact
        skipped += had_bound and world._contact_bound is not None and not exact
        if world.done:
            break
    assert contacts > 20  # the drive touches stalks often: the test can fail
    assert skipped > 100  # ... and the bound skips checks between them


def test_runs_with_and_without_the_bound_record_the_same_interventions() -> None:
    runs = []
    for exact in (False, True):
        world = _world(0.45, "straight", interventions=True)
        if exact:  # the check before the bound existed: every stalk, every tick
            world._stalk_contact = world._stalk_contact_exact  # type: ignore[method-assign]
        rng = np.random.default_rng(4)
        for _ in range(2500):
            _swerve(world, rng)
            world.step()
        runs.append(world.interventions)
    assert len(runs[0]) > 5
    assert runs[0] == runs[1]
