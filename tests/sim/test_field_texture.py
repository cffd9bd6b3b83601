"""The ground texture made on first use: the same tile, and the same stream after it."""

from __future__ import annotations

import numpy as np
import pytest

from sim.field import _skip_texture, generate_field, ground_texture
from sim.scenario import scenario_from_dict


@pytest.mark.parametrize(
    "sections",
    [
        {"ground": {"residue_cover": 0.4}, "lighting": {"overcast": 0.0, "sun_elevation_deg": 50}},
        {"ground": {"residue_cover": 0.0}, "lighting": {"overcast": 1.0}},
    ],
)
def test_skipping_the_texture_draws_what_making_it_draws(sections: dict) -> None:
    data = {"seed": 8, "rows": {"row_length_m": 10.0}, **sections}
    sc = scenario_from_dict(data)
    made, skipped = np.random.default_rng(1), np.random.default_rng(1)
    tile = ground_texture(sc, made)
    state = _skip_texture(sc, skipped)
    assert made.random() == skipped.random()  # both streams go on from the same point
    again = np.random.Generator(np.random.PCG64())
    again.bit_generator.state = state
    np.testing.assert_array_equal(ground_texture(sc, again), tile)
    assert tile.std() > 1.0  # a real tile, not the blank that skipping makes


def test_a_fields_texture_is_made_on_first_use_from_its_saved_stream() -> None:
    sc = scenario_from_dict({"seed": 2, "rows": {"row_length_m": 10.0}})
    field = generate_field(sc)
    assert "ground_texture" not in field.__dict__  # not made with the field
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = field.texture_rng_state
    np.testing.assert_array_equal(field.ground_texture, ground_texture(sc, rng))
    assert field.ground_texture is field.ground_texture  # made once
