"""Scenario files: shipped ones load, bad ones are refused with the key named."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.scenario import (
    ScenarioError,
    load_scenario,
    scenario_from_dict,
    scenario_names,
    schema_markdown,
    suite,
)

SHIPPED = {
    "early-straight",
    "late-straight",
    "late-curved",
    "late-gaps",
    "late-weeds-occlusion",
    "soybean-early",
    "soybean-mid",
    "bumpy",
}


def test_shipped_scenarios_and_standard_suite() -> None:
    assert set(scenario_names()) >= SHIPPED
    standard = suite("standard")
    assert {s.name for s in standard} == SHIPPED
    by_name = {s.name: s for s in standard}
    assert by_name["late-curved"].rows.shape == "arc"
    assert (
        by_name["late-curved"].crop.plant_height_m == by_name["late-straight"].crop.plant_height_m
    )  # via base
    assert by_name["soybean-mid"].crop.kind == "soybean"
    assert by_name["late-gaps"].gaps.long_rate_per_m > 0
    assert not by_name["early-straight"].canopy_closed and by_name["late-straight"].canopy_closed


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[crop]\nleaf_lenght_m = 0.5\n",
            "unknown key 'crop.leaf_lenght_m'; did you mean 'leaf_length_m'",
        ),
        ("[crop]\nrow_spacing_m = 5.0\n", r"crop.row_spacing_m = 5 is out of range \[0.3, 1.5\] m"),
        ('[crop]\nkind = "wheat"\n', "crop.kind = 'wheat' is not one of corn, soybean"),
        ("[rows]\ncount = 2.5\n", "rows.count must be a whole number"),
        ('[lighting]\novercast = "yes"\n', "lighting.overcast must be a number"),
        ("[weather]\nrain = 1\n", "unknown key 'weather'"),
        ("seed = -3\n", "seed must be a whole number"),
        ("[gaps]\nlength_min_m = 2.0\nlength_max_m = 1.0\n", "gaps.length_min_m .* exceeds"),
        ('[rows]\nshape = "arc"\ncount = 12\ncurve_radius_m = 3.0\n', "too tight"),
        ('base = "no-such"\n', "no shipped scenario named 'no-such'"),
        ("[crop\n", "is not valid TOML"),
    ],
)
def test_bad_scenario_files_name_the_key(tmp_path, text, message) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


def test_file_with_base_overrides_only_what_it_says(tmp_path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(
        'name = "mine"\nbase = "late-straight"\nseed = 9\n[crop]\nplant_height_m = 1.8\n'
    )
    s = load_scenario(path)
    base = load_scenario("late-straight")
    assert (s.name, s.seed, s.crop.plant_height_m) == ("mine", 9, 1.8)
    assert s.crop.leaf_length_m == base.crop.leaf_length_m


def test_unknown_name_lists_shipped() -> None:
    with pytest.raises(ScenarioError, match=r"shipped: .*late-straight"):
        load_scenario("late-stright")
    with pytest.raises(ScenarioError, match="no suite named"):
        suite("nope")


def test_schema_documents_every_key() -> None:
    table = schema_markdown()
    for key in (
        "crop.row_spacing_m",
        "gaps.long_rate_per_m",
        "lighting.sun_elevation_deg",
        "camera.leaf_over_lens_per_min",
        "robot.speed_mps",
    ):
        assert f"`{key}`" in table
    assert scenario_from_dict({}).name == "custom"


def test_docs_hold_the_current_schema() -> None:
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[2] / "docs" / "scenarios.md").read_text(
        encoding="utf-8"
    )
    assert schema_markdown() in docs, (
        "docs/scenarios.md is stale: paste `cropfollow sim schema` into it"
    )


def test_render_section_picks_the_look_and_checks_its_values() -> None:
    assert scenario_from_dict({}).render.look == "classic"
    sc = scenario_from_dict({"render": {"look": "field", "jpeg_quality": 60, "gamma": 1.2}})
    assert (sc.render.look, sc.render.jpeg_quality, sc.render.gamma) == ("field", 60, 1.2)
    with pytest.raises(ScenarioError, match=r"render.look = 'photo' is not one of classic, field"):
        scenario_from_dict({"render": {"look": "photo"}})
    with pytest.raises(ScenarioError, match=r"render.jpeg_quality = 5 is too low"):
        scenario_from_dict({"render": {"jpeg_quality": 5}})
    with pytest.raises(ScenarioError, match=r"render.vignetting = 2 is out of range"):
        scenario_from_dict({"render": {"vignetting": 2.0}})
    with pytest.raises(ScenarioError, match=r"unknown key 'render.looks'; did you mean 'look'"):
        scenario_from_dict({"render": {"looks": "field"}})
    assert "`render.look`" in schema_markdown()


def test_a_base_can_be_a_scenario_file_relative_to_the_one_that_names_it(tmp_path) -> None:
    (tmp_path / "fields").mkdir()
    (tmp_path / "fields" / "north.toml").write_text(
        'base = "late-straight"\nname = "north"\n[crop]\nrow_spacing_m = 0.9\n'
    )
    (tmp_path / "runs").mkdir()
    run = tmp_path / "runs" / "north-low-sun.toml"
    run.write_text(
        'base = "../fields/north.toml"\nname = "north-low-sun"\n[lighting]\nsun_elevation_deg = 8.0\n'
    )
    sc = load_scenario(run)
    assert (sc.name, sc.crop.row_spacing_m, sc.lighting.sun_elevation_deg) == (
        "north-low-sun",
        0.9,
        8.0,
    )
    assert sc.crop.growth_stage == "late"  # from the shipped scenario under the file
    missing = tmp_path / "runs" / "bad.toml"
    missing.write_text('base = "../fields/south.toml"\n')
    with pytest.raises(ScenarioError, match=r"base file '../fields/south.toml' \(relative to"):
        load_scenario(missing)
    loop = tmp_path / "loop.toml"
    loop.write_text('base = "loop.toml"\n')
    with pytest.raises(ScenarioError, match="nest too deep"):
        load_scenario(loop)


def test_the_docs_example_fields_load_with_what_they_say() -> None:
    # docs/simulator.md draws these with `cropfollow sim preview`
    examples = Path(__file__).resolve().parents[2] / "docs" / "examples"
    sun = load_scenario(examples / "sun-ahead-early.toml")
    assert sun.render.look == "field" and sun.lighting.sun_azimuth_deg == 0.0
    mid = load_scenario(examples / "row-shadows-mid.toml")
    grey = load_scenario(examples / "row-shadows-mid-overcast.toml")
    assert mid.lighting.overcast == 0.0 and grey.lighting.overcast == 1.0
    assert grey.lighting.sun_azimuth_deg == mid.lighting.sun_azimuth_deg == 90.0
    assert grey.render.look == "field" and grey.seed == mid.seed
