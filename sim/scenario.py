"""Scenarios: TOML files that say what field, crop, weather and robot a simulation runs.

Every value has a unit, a range and a one-line description in the schema below; a file with
an unknown key or a value out of range is refused with a message that names the key. A
scenario may start from another with ``base = "NAME"`` and override some values. The named
scenarios live in ``sim/scenarios/*.toml``; suites (lists of them) in ``suites.toml``.
``cropfollow sim schema`` prints the schema; docs/scenarios.md holds it.
"""

from __future__ import annotations

import difflib
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from robot_agent.estimator import LANE_WIDTH_M
from sim.robot import BODY_LENGTH_M, BODY_WIDTH_M, MAX_SPEED_MPS, TRACK_M

SCENARIO_DIR = "scenarios"


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the key and says what is allowed."""


def _f(
    default: Any,
    doc: str,
    lo: float | None = None,
    hi: float | None = None,
    unit: str = "",
    choices: tuple[str, ...] | None = None,
) -> Any:
    return field(
        default=default, metadata={"doc": doc, "lo": lo, "hi": hi, "unit": unit, "choices": choices}
    )


@dataclass(frozen=True)
class CropSpec:
    kind: str = _f("corn", "crop species", choices=("corn", "soybean"))
    growth_stage: str = _f("late", "growth stage", choices=("early", "mid", "late"))
    row_spacing_m: float = _f(LANE_WIDTH_M, "distance between neighbouring rows", 0.3, 1.5, "m")
    row_spacing_jitter_m: float = _f(
        0.02, "std of each row's offset from its nominal place", 0.0, 0.15, "m"
    )
    row_wander_m: float = _f(
        0.02, "amplitude of a row's slow lateral wander along its length", 0.0, 0.15, "m"
    )
    plant_spacing_m: float = _f(0.18, "mean distance between plants along a row", 0.03, 1.0, "m")
    plant_spacing_jitter: float = _f(0.25, "relative std of the plant spacing", 0.0, 1.0)
    plant_offset_m: float = _f(
        0.015, "std of a plant's lateral offset from its row line", 0.0, 0.1, "m"
    )
    plant_height_m: float = _f(2.2, "mean plant height", 0.05, 4.0, "m")
    plant_height_jitter: float = _f(0.1, "relative std of the plant height", 0.0, 0.5)
    stalk_diameter_m: float = _f(0.025, "stalk (stem) diameter at the base", 0.002, 0.06, "m")
    leaves_per_plant: int = _f(12, "leaves per plant (soybean: leaflets per clump)", 1, 60)
    leaf_length_m: float = _f(0.85, "mean leaf length", 0.02, 1.5, "m")
    leaf_width_m: float = _f(0.08, "mean leaf width", 0.005, 0.3, "m")
    leaf_rise_deg: float = _f(
        40.0, "angle above horizontal at which a leaf leaves the stalk", 0.0, 90.0, "°"
    )
    leaf_droop: float = _f(
        0.7, "how far a leaf arches down towards its tip (0 straight, 1 to vertical)", 0.0, 1.5
    )
    leaf_across_row: float = _f(
        0.6, "how much leaves point across the row, into the lanes (0 random, 1 all)", 0.0, 1.0
    )
    lodged_per_m: float = _f(
        0.0, "lodged stalks per metre of row, leaning or fallen into a lane", 0.0, 2.0, "1/m"
    )
    lodged_lean_min_deg: float = _f(
        30.0, "smallest lean of a lodged stalk from vertical", 5.0, 90.0, "°"
    )
    lodged_lean_max_deg: float = _f(
        80.0,
        "largest lean of a lodged stalk from vertical (90: flat on the ground)",
        5.0,
        90.0,
        "°",
    )


@dataclass(frozen=True)
class RowSpec:
    row_length_m: float = _f(60.0, "length of the rows", 5.0, 1000.0, "m")
    count: int = _f(4, "rows in the field; the robot drives the middle lane", 2, 12)
    shape: str = _f(
        "straight", "shape of the rows' centre line", choices=("straight", "arc", "s-curve")
    )
    curve_radius_m: float = _f(
        30.0, "radius of an arc, or the tightest radius of an S-curve", 2.0, 10000.0, "m"
    )
    s_period_m: float = _f(
        40.0, "length of one full left-right period of an S-curve", 5.0, 1000.0, "m"
    )
    headland_m: float = _f(
        5.0,
        "open ground beyond the rows' end (the headland, where a robot turns): the camera sees "
        "the rows end and the lane's line runs on over it",
        1.0,
        100.0,
        "m",
    )
    planter_rows: int = _f(
        0,
        "rows a planter sows in one pass; they share one offset and wander (0: every row on its own)",
        0,
        24,
    )
    guess_row_offset_m: float = _f(
        0.0,
        "the guess row between two planter passes: its spacing minus crop.row_spacing_m",
        -0.3,
        0.3,
        "m",
    )
    lane: str = _f(
        "in-pass",
        "with planter passes: the robot's lane inside a pass, or the guess row between two",
        choices=("in-pass", "guess-row"),
    )


@dataclass(frozen=True)
class GapSpec:
    rate_per_m: float = _f(
        0.05, "emergence gaps (missing plants) per metre of row", 0.0, 2.0, "1/m"
    )
    length_min_m: float = _f(0.3, "shortest gap", 0.0, 20.0, "m")
    length_max_m: float = _f(0.9, "longest gap", 0.0, 20.0, "m")
    long_rate_per_m: float = _f(0.0, "long gaps (several metres) per metre of row", 0.0, 0.5, "1/m")
    long_length_min_m: float = _f(2.0, "shortest long gap", 0.0, 50.0, "m")
    long_length_max_m: float = _f(5.0, "longest long gap", 0.0, 50.0, "m")
    rows: str = _f(
        "both",
        "rows with gaps: both (every row) or only the lane's left or right row",
        choices=("both", "left", "right"),
    )


@dataclass(frozen=True)
class GroundSpec:
    weeds_per_m2: float = _f(0.0, "weed plants per square metre of lane", 0.0, 50.0, "1/m²")
    weed_height_m: float = _f(
        0.15, "mean weed height; weeds of 0.8 m or more have a stem the body hits", 0.01, 3.0, "m"
    )
    residue_cover: float = _f(
        0.0562,
        "share of the soil covered by crop residue (measured on the tile, at most 0.95)",
        0.0,
        1.0,
    )
    soil_moisture: float = _f(0.4, "0 dry and light, 1 wet and dark soil", 0.0, 1.0)
    roughness_roll_deg: float = _f(1.0, "std of terrain roll under the robot", 0.0, 15.0, "°")
    roughness_pitch_deg: float = _f(1.0, "std of terrain pitch under the robot", 0.0, 15.0, "°")
    roughness_wavelength_m: float = _f(0.8, "typical length of a bump", 0.1, 20.0, "m")
    slope_deg: float = _f(
        0.0, "sustained slope along the rows, uphill ahead positive", -15.0, 15.0, "°"
    )
    side_slope_deg: float = _f(
        0.0,
        "sustained slope across the rows, left side up positive; the body drifts downhill",
        -15.0,
        15.0,
        "°",
    )


@dataclass(frozen=True)
class LightingSpec:
    sun_elevation_deg: float = _f(45.0, "sun above the horizon", 0.0, 90.0, "°")
    sun_azimuth_deg: float = _f(
        30.0, "sun direction relative to the rows, counter-clockwise", -180.0, 180.0, "°"
    )
    overcast: float = _f(0.2, "0 clear sky with hard shadows, 1 fully overcast", 0.0, 1.0)
    canopy_darkness: float = _f(0.0, "how much a closed canopy darkens the lane", 0.0, 1.0)
    exposure_jitter: float = _f(0.1, "relative std of frame-to-frame exposure", 0.0, 1.0)


@dataclass(frozen=True)
class CameraSpec:
    height_m: float = _f(0.32, "camera height above the ground on level terrain", 0.05, 2.0, "m")
    pitch_deg: float = _f(10.0, "camera mount pitch, down positive", -10.0, 45.0, "°")
    forward_m: float = _f(0.25, "camera ahead of the body centre", -0.5, 1.0, "m")
    fps: float = _f(15.0, "frame rate", 0.5, 60.0, "Hz")
    noise_std: float = _f(3.0, "std of the sensor's pixel noise, in 8-bit grey levels", 0.0, 40.0)
    motion_blur: float = _f(0.5, "blur per unit of motion (0 none, 1 a 1/30 s exposure)", 0.0, 3.0)
    leaf_over_lens_per_min: float = _f(
        0.0, "leaves brushing over the lens per minute of driving", 0.0, 60.0, "1/min"
    )


@dataclass(frozen=True)
class RenderSpec:
    """How frames are drawn. The "classic" look ignores every key here but ``look``."""

    look: str = _f(
        "classic",
        "renderer look: classic (flat capsule leaves) or field (strap leaves, sky, camera model)",
        choices=("classic", "field"),
    )
    exposure_ev: float = _f(
        0.0, "field look: exposure compensation of the auto-exposure", -3.0, 3.0, "EV"
    )
    exposure_ev_jitter: float = _f(
        0.25,
        "field look: std of a run's exposure offset (cameras meter differently)",
        0.0,
        2.0,
        "EV",
    )
    sunfleck_gain: float = _f(
        3.5, "field look: direct sun over shade light; high values clip sunflecks", 1.0, 10.0
    )
    white_balance_jitter: float = _f(
        0.06, "field look: relative std of a run's red and blue gains", 0.0, 0.3
    )
    gamma: float = _f(1.0, "field look: tone curve exponent (1 the palette as is)", 0.4, 2.5)
    gamma_jitter: float = _f(0.08, "field look: std of a run's gamma", 0.0, 0.5)
    vignetting: float = _f(0.35, "field look: light lost in the image corners", 0.0, 0.9)
    jpeg_quality: int = _f(
        80, "field look: JPEG quality of the camera's stream, ±10 per run (0: no JPEG)", 0, 100
    )
    rolling_shutter: float = _f(
        1.0,
        "field look: rolling-shutter skew and wobble per unit of motion (1: 25 ms readout)",
        0.0,
        5.0,
    )
    skyline: float = _f(
        1.0, "field look: tree lines and buildings on the horizon (0 none, 1 typical)", 0.0, 2.0
    )


@dataclass(frozen=True)
class SensorSpec:
    gyro_noise_radps: float = _f(0.005, "std of gyro white noise", 0.0, 0.5, "rad/s")
    gyro_bias_walk_radps: float = _f(0.0005, "gyro bias random walk per √s", 0.0, 0.05, "rad/s/√s")
    # design choice: MEMS IMUs' fused roll/pitch are specified at a few tenths of a degree
    attitude_noise_deg: float = _f(
        0.3, "std of the IMU's roll and pitch (its accelerometer's attitude)", 0.0, 5.0, "deg"
    )
    encoder_noise_mps: float = _f(0.01, "std of each wheel speed reading", 0.0, 0.5, "m/s")
    lidar_height_m: float = _f(0.50, "height of the LiDAR scan plane", 0.02, 2.0, "m")
    lidar_noise_m: float = _f(0.01, "std of LiDAR range noise", 0.0, 0.2, "m")


@dataclass(frozen=True)
class RobotSpec:
    speed_mps: float = _f(
        0.6, "cruise speed along the row, at most the body's top speed", 0.05, MAX_SPEED_MPS, "m/s"
    )
    yaw_slip: float = _f(0.1, "share of commanded yaw rate lost to skid", 0.0, 0.8)
    speed_slip: float = _f(0.03, "share of wheel speed lost to slip", 0.0, 0.5)
    # TerraSentia's by default (sim/robot.py: EarthSense's published dimensions)
    track_m: float = _f(TRACK_M, "geometric track, wheel centre to wheel centre", 0.1, 1.5, "m")
    body_width_m: float = _f(BODY_WIDTH_M, "footprint width, wheels included", 0.1, 1.6, "m")
    body_length_m: float = _f(BODY_LENGTH_M, "footprint length", 0.1, 2.0, "m")


@dataclass(frozen=True)
class Scenario:
    name: str = "custom"
    description: str = ""
    seed: int = 0
    crop: CropSpec = field(default_factory=CropSpec)
    rows: RowSpec = field(default_factory=RowSpec)
    gaps: GapSpec = field(default_factory=GapSpec)
    ground: GroundSpec = field(default_factory=GroundSpec)
    lighting: LightingSpec = field(default_factory=LightingSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    robot: RobotSpec = field(default_factory=RobotSpec)
    render: RenderSpec = field(default_factory=RenderSpec)

    @property
    def canopy_closed(self) -> bool:
        """Late corn: the leaves of neighbouring rows meet over the lane and hide the sky."""
        c = self.crop
        return (
            c.kind == "corn" and c.plant_height_m > 1.5 and c.leaf_length_m > 0.5 * c.row_spacing_m
        )

    def with_seed(self, seed: int) -> Scenario:
        return replace(self, seed=seed)


SECTIONS: dict[str, type] = {
    "crop": CropSpec,
    "rows": RowSpec,
    "gaps": GapSpec,
    "ground": GroundSpec,
    "lighting": LightingSpec,
    "camera": CameraSpec,
    "sensors": SensorSpec,
    "robot": RobotSpec,
    "render": RenderSpec,
}
TOP_KEYS = ("name", "description", "seed", "base")


def _suggest(key: str, allowed: list[str]) -> str:
    close = difflib.get_close_matches(key, allowed, n=1)
    return f"; did you mean {close[0]!r}?" if close else f"; allowed: {', '.join(allowed)}"


def _value(section: str, spec: Any, key: str, value: Any, source: str) -> Any:
    meta = spec.metadata
    where = f"{source}: {section}.{key}" if section else f"{source}: {key}"
    kind = (
        spec.type
        if isinstance(spec.type, type)
        else {"float": float, "int": int, "str": str}[spec.type]
    )
    if kind is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{where} must be a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ScenarioError(f"{where} = {value!r} is not one of {', '.join(choices)}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{where} must be a number, got {value!r}")
    if kind is int:
        if isinstance(value, float) and not value.is_integer():
            raise ScenarioError(f"{where} must be a whole number, got {value!r}")
        value = int(value)
    else:
        value = float(value)
    lo, hi, unit = meta.get("lo"), meta.get("hi"), meta.get("unit") or ""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ScenarioError(
            f"{where} = {value:g} is out of range [{lo:g}, {hi:g}] {unit}".rstrip()
            + f" ({meta['doc']})"
        )
    return value


def _is_file_ref(base: str) -> bool:
    return base.endswith(".toml") or "/" in base or "\\" in base


def _base_file(base: str, base_dir: Path | None, source: str) -> tuple[dict[str, Any], Path]:
    """A ``base`` that names a TOML file: relative to the including file's folder."""
    path = Path(base).expanduser()
    if not path.is_absolute():
        path = (base_dir or Path.cwd()) / path
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        where = f" (relative to {base_dir})" if base_dir and not Path(base).is_absolute() else ""
        raise ScenarioError(
            f"{source}: base file {base!r}{where} cannot be read: {exc.strerror or exc}; give "
            "a shipped scenario's name or the path of a scenario file"
        ) from exc
    try:
        return tomllib.loads(text), path
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: base file {path} is not valid TOML: {exc}") from exc


def scenario_from_dict(
    data: dict[str, Any],
    source: str = "scenario",
    _depth: int = 0,
    base_dir: Path | None = None,
) -> Scenario:
    """Build and validate a scenario from parsed TOML. ``base`` names a shipped scenario, or
    a scenario file (a path ending in .toml, relative to ``base_dir``: the folder of the file
    being read) whose values this one overrides."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario is a TOML table")
    unknown = [k for k in data if k not in TOP_KEYS and k not in SECTIONS]
    if unknown:
        raise ScenarioError(
            f"{source}: unknown key {unknown[0]!r}" + _suggest(unknown[0], [*TOP_KEYS, *SECTIONS])
        )
    if "base" in data:
        if _depth > 8:
            raise ScenarioError(f"{source}: 'base' scenarios nest too deep (a cycle?)")
        base = data["base"]
        if not isinstance(base, str):
            raise ScenarioError(
                f"{source}: base must be the name of a shipped scenario or a scenario file's "
                f"path, got {base!r}"
            )
        if _is_file_ref(base):
            base_data, base_path = _base_file(base, base_dir, source)
            scenario = scenario_from_dict(base_data, str(base_path), _depth + 1, base_path.parent)
        else:
            scenario = scenario_from_dict(_named_dict(base), f"scenario {base!r}", _depth + 1)
    else:
        scenario = Scenario()
    top: dict[str, Any] = {}
    for key in ("name", "description"):
        if key in data:
            if not isinstance(data[key], str):
                raise ScenarioError(f"{source}: {key} must be a string, got {data[key]!r}")
            top[key] = data[key]
    if "seed" in data:
        if isinstance(data["seed"], bool) or not isinstance(data["seed"], int) or data["seed"] < 0:
            raise ScenarioError(f"{source}: seed must be a whole number ≥ 0, got {data['seed']!r}")
        top["seed"] = data["seed"]
    sections: dict[str, Any] = {}
    for name, cls in SECTIONS.items():
        if name not in data:
            continue
        table = data[name]
        if not isinstance(table, dict):
            raise ScenarioError(f"{source}: [{name}] must be a table of keys")
        specs = {f.name: f for f in fields(cls)}
        for key in table:
            if key not in specs:
                raise ScenarioError(
                    f"{source}: unknown key '{name}.{key}'" + _suggest(key, list(specs))
                )
        values = {k: _value(name, specs[k], k, v, source) for k, v in table.items()}
        sections[name] = replace(getattr(scenario, name), **values)
    result = replace(scenario, **top, **sections)
    _check_consistency(result, source)
    return result


def _check_consistency(s: Scenario, source: str) -> None:
    g = s.gaps
    if g.length_min_m > g.length_max_m:
        raise ScenarioError(
            f"{source}: gaps.length_min_m ({g.length_min_m:g}) exceeds gaps.length_max_m ({g.length_max_m:g})"
        )
    if g.long_length_min_m > g.long_length_max_m:
        raise ScenarioError(
            f"{source}: gaps.long_length_min_m ({g.long_length_min_m:g}) exceeds gaps.long_length_max_m ({g.long_length_max_m:g})"
        )
    r = s.robot
    if r.body_width_m < r.track_m:
        raise ScenarioError(
            f"{source}: robot.body_width_m ({r.body_width_m:g}) is less than robot.track_m "
            f"({r.track_m:g}); the footprint includes the wheels, so make it at least the track"
        )
    c = s.crop
    if c.lodged_lean_min_deg > c.lodged_lean_max_deg:
        raise ScenarioError(
            f"{source}: crop.lodged_lean_min_deg ({c.lodged_lean_min_deg:g}) exceeds "
            f"crop.lodged_lean_max_deg ({c.lodged_lean_max_deg:g})"
        )
    if s.rows.lane == "in-pass" and s.rows.planter_rows == 1:
        raise ScenarioError(
            f"{source}: rows.planter_rows = 1 puts every lane between two passes; use "
            'rows.lane = "guess-row", 0 (no passes) or 2 or more'
        )
    if s.rows.planter_rows == 0 and (s.rows.guess_row_offset_m != 0.0 or s.rows.lane != "in-pass"):
        raise ScenarioError(
            f"{source}: rows.guess_row_offset_m and rows.lane need planter passes; set "
            "rows.planter_rows (rows per pass, e.g. 8)"
        )
    q = s.render.jpeg_quality
    if 0 < q < 10:
        raise ScenarioError(
            f"{source}: render.jpeg_quality = {q} is too low to be a camera's; use 0 (off) or 10–100"
        )
    half_field = 0.5 * s.crop.row_spacing_m * (s.rows.count - 1)
    if s.rows.shape != "straight" and s.rows.curve_radius_m <= half_field + 0.5:
        raise ScenarioError(
            f"{source}: rows.curve_radius_m = {s.rows.curve_radius_m:g} m is too tight for "
            f"{s.rows.count} rows {s.crop.row_spacing_m:g} m apart; use more than {half_field + 0.5:.1f} m"
        )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``late-straight``) or a TOML file by path."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(f"cannot read scenario file {path}: {exc.strerror or exc}") from exc
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{path} is not valid TOML: {exc}") from exc
        return scenario_from_dict(data, str(path), base_dir=path.resolve().parent)
    return scenario_from_dict(_named_dict(str(name_or_path)), f"scenario {name_or_path!r}")


def _named_dict(name: str) -> dict[str, Any]:
    root = resources.files("sim") / SCENARIO_DIR
    candidate = root / f"{name}.toml"
    if not candidate.is_file():
        raise ScenarioError(
            f"no shipped scenario named {name!r}; shipped: {', '.join(scenario_names())}"
        )
    return tomllib.loads(candidate.read_text(encoding="utf-8"))


def scenario_names() -> list[str]:
    root = resources.files("sim") / SCENARIO_DIR
    return sorted(
        p.name[: -len(".toml")]
        for p in root.iterdir()
        if p.name.endswith(".toml") and p.name != "suites.toml"
    )


def suite(name: str) -> list[Scenario]:
    """The scenarios of a named suite (``standard``)."""
    data = tomllib.loads(
        (resources.files("sim") / SCENARIO_DIR / "suites.toml").read_text(encoding="utf-8")
    )
    if name not in data:
        raise ScenarioError(f"no suite named {name!r}; suites: {', '.join(sorted(data))}")
    return [load_scenario(n) for n in data[name]["scenarios"]]


def schema_markdown() -> str:
    """The scenario schema as a markdown table per section (docs/scenarios.md embeds it)."""
    out = ["| key | default | range | unit | meaning |", "|---|---|---|---|---|"]
    out.append("| `name` | `custom` | | | the scenario's name |")
    out.append("| `description` | | | | one line for people |")
    out.append("| `seed` | `0` | ≥ 0 | | random seed of the field and every noise source |")
    out.append(
        "| `base` | | a shipped name, or a scenario file's path (.toml, relative to this file) "
        "| | start from that scenario and override |"
    )
    for section, cls in SECTIONS.items():
        for f in fields(cls):
            m = f.metadata
            rng = " / ".join(m["choices"]) if m["choices"] else f"{m['lo']:g} – {m['hi']:g}"
            out.append(
                f"| `{section}.{f.name}` | `{f.default}` | {rng} | {m['unit']} | {m['doc']} |"
            )
    return "\n".join(out) + "\n"
