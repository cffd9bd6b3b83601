"""Contact sheets in either renderer look, from the library and from `cropfollow sim preview`."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cropfollow_tools.cli import main
from sim.preview import PREVIEW_POSES, contact_sheet, with_look
from sim.scenario import scenario_from_dict

SMALL = {"base": "early-straight", "rows": {"row_length_m": 25.0}}


def test_contact_sheet_shows_the_look_asked_for() -> None:
    sc = scenario_from_dict(SMALL)
    classic = contact_sheet([sc])
    field = contact_sheet([sc], look="field")
    assert classic.shape == field.shape == (22 + 240 + 16, 320 * len(PREVIEW_POSES), 3)
    assert np.abs(classic.astype(float) - field.astype(float)).mean() > 10
    assert contact_sheet([with_look(sc, "field")]).tobytes() == field.tobytes()
    assert with_look(sc, "field").render.look == "field" and sc.render.look == "classic"
    with pytest.raises(ValueError, match="unknown renderer look 'photo'"):
        with_look(sc, "photo")


def test_sim_preview_command_takes_a_look(tmp_path) -> None:
    out = tmp_path / "sheet.png"
    args = ["sim", "preview", "--scenario", "early-straight", "--look", "field", "--out", str(out)]
    assert main(args) == 0
    sheet = cv2.imread(str(out))
    assert sheet.shape == (22 + 240 + 16, 6 * 320, 3)
    expected = contact_sheet([scenario_from_dict({"base": "early-straight"})], look="field")
    np.testing.assert_array_equal(sheet, expected)
