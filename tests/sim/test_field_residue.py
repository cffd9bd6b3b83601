"""Residue cover means what it says: the share of the classic look's soil tile that residue
lines cover, measured by drawing the tile's own lines into a mask, is the scenario's value."""

from __future__ import annotations

import numpy as np
import pytest

from sim.field import (
    RESIDUE_LINE_AREA_PX,
    RESIDUE_MAX_COVER,
    TEXTURE_PX,
    ground_texture,
    residue_line_count,
)
from sim.scenario import scenario_from_dict


def _measured_cover(cover: float, seed: int) -> float:
    sc = scenario_from_dict({"seed": seed, "ground": {"residue_cover": cover}})
    mask = np.zeros((TEXTURE_PX, TEXTURE_PX), np.uint8)
    ground_texture(sc, np.random.default_rng(seed), residue_mask=mask)
    return float(np.mean(mask > 0))


@pytest.mark.parametrize("cover", [0.03, 0.1, 0.3, 0.6, 0.9])
def test_measured_cover_is_the_value(cover: float) -> None:
    measured = [_measured_cover(cover, seed) for seed in (1, 2)]
    assert np.mean(measured) == pytest.approx(cover, abs=0.02)


def test_no_residue_and_the_cap() -> None:
    assert _measured_cover(0.0, 1) == 0.0
    assert residue_line_count(1.0) == residue_line_count(RESIDUE_MAX_COVER)
    assert residue_line_count(0.5) > 2 * residue_line_count(0.25)  # overlap: more than linear


def test_the_line_area_constant_is_what_a_tile_measures() -> None:
    """RESIDUE_LINE_AREA_PX from a light tile's own lines (little overlap), over seeds."""
    cover = 0.2
    count = residue_line_count(cover)
    measured = np.mean([_measured_cover(cover, seed) for seed in (3, 4, 5, 6)])
    area = -np.log1p(-measured) * TEXTURE_PX * TEXTURE_PX / count
    assert area == pytest.approx(RESIDUE_LINE_AREA_PX, rel=0.05)
