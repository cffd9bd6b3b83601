"""The field look's soil: the residue drawn covers the share of the soil that
``ground.residue_cover`` says."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scenario import scenario_from_dict
from sim.textures import RESIDUE_COVER_MAX, residue_count, residue_mask, residue_strokes, soil_tile


@pytest.mark.parametrize("cover", [0.05, 0.2, 0.5, 0.8])
def test_measured_residue_cover_is_the_value(cover: float) -> None:
    for seed in (0, 1):
        strokes = residue_strokes(np.random.default_rng(seed), cover, 512)
        assert abs(float(residue_mask(strokes).mean()) - cover) < 0.03


def test_full_cover_is_capped_and_bad_cover_refused() -> None:
    strokes = residue_strokes(np.random.default_rng(0), 1.0, 512)
    assert abs(float(residue_mask(strokes).mean()) - RESIDUE_COVER_MAX) < 0.03
    assert residue_count(0.0, 512) == 0
    with pytest.raises(ValueError, match="residue cover"):
        residue_count(1.5, 512)


def test_the_soil_tile_draws_the_residue_it_counts() -> None:
    # Same seed, with and without residue: the tiles differ where the straw lies.
    tiles = []
    for cover in (0.0, 0.4):
        sc = scenario_from_dict({"base": "early-straight", "ground": {"residue_cover": cover}})
        tiles.append(soil_tile(sc, np.random.default_rng(3), 512, 0.008, 0.5, 2.0))
    changed = (tiles[0] != tiles[1]).any(axis=2).mean()
    assert abs(changed - 0.4) < 0.04, changed
