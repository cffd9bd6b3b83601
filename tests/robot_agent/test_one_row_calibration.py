"""The network's φ and d on rendered frames with one row missing, against both rows there:
why sim-0.2's network is not trusted from one row (its φ turns towards the missing row), and
whether a package's results are: the shipped package's, or a candidate's named by
``CROPFOLLOW_MEASURE_MODEL`` and ``CROPFOLLOW_MEASURE_KEY``
(tests/robot_agent/gap_crossing.measured_model). Each package is measured twice: its main
network alone on every frame ("main"), and as the robot runs it ("package": with a one-row
network, that network answers where the main one sees one row). Prints the table
docs/perception.md ("Following one row") quotes:

    CROPFOLLOW_MEASURE_MODEL=sim-0.3.cfpkg CROPFOLLOW_MEASURE_KEY=KEY.pub \
        .venv/bin/python -m pytest tests/robot_agent/test_one_row_calibration.py -m slow -s

The fields are the gap measurement's and the long-gap field's (gaps-5m, early-long-gaps; in no
suite and in no training set), seeds 300-303, poses within 10 cm and 6° of the lane centre.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.closed_loop import DEFAULT_KEY, DEFAULT_MODEL, LoopSpec, sim_geometry
from sim.scenario import load_scenario
from tests.robot_agent.gap_crossing import measured_model
from tests.robot_agent.test_row_visibility_calibration import (
    PRESENT,
    _frames_near_centre,
    _row_plants,
)

SCENARIOS = ("gaps-5m", "early-long-gaps")
FIELDS = 4
POSES = 50


def _models() -> dict[str, tuple]:  # type: ignore[type-arg]
    """name → (package, key, use_one_row_network)."""
    models = {
        "shipped main": (DEFAULT_MODEL, DEFAULT_KEY, False),
        "shipped package": (DEFAULT_MODEL, DEFAULT_KEY, True),
    }
    candidate = measured_model()
    if candidate != (DEFAULT_MODEL, DEFAULT_KEY):
        models["candidate main"] = (*candidate, False)
        models["candidate package"] = (*candidate, True)
    return models


def _errors(models: dict[str, tuple]) -> dict[tuple[str, str, str], list[tuple[float, float]]]:  # type: ignore[type-arg]
    """(model, scenario, rows: both / no left / no right) → (φ error °, d error) per frame."""
    from robot_agent.perception import Perception

    rng = np.random.default_rng(7)
    out: dict[tuple[str, str, str], list[tuple[float, float]]] = {}
    for name in SCENARIOS:
        base = load_scenario(name)
        nets = {
            m: Perception.from_file(
                path, [key], geometry=sim_geometry(LoopSpec(base)), use_one_row_network=both
            )
            for m, (path, key, both) in models.items()
        }
        for world, image, t, tilt in _frames_near_centre(base, 300, rng, 0.10, 6.0, FIELDS, POSES):
            left, right = _row_plants(world, t.s_m)
            if min(left, right) >= PRESENT:
                rows = "both"
            elif max(left, right) >= PRESENT and min(left, right) == 0:
                rows = "no left" if left == 0 else "no right"
            else:
                continue
            for m, net in nets.items():
                r = net.predict_image(image, 0.0, tilt)
                out.setdefault((m, name, rows), []).append(
                    (r.heading_deg - t.heading_deg, r.distance_ratio - t.distance_ratio)
                )
    return out


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="the shipped model is absent")
def test_with_one_row_missing_the_main_network_turns_towards_it_and_the_package_does_not() -> None:
    models = _models()
    table = _errors(models)
    print("\nmodel | scenario | rows | frames | φ mean / L1 (°) | d mean / L1")
    for (m, name, rows), v in sorted(table.items()):
        a = np.asarray(v)
        print(
            f"{m} | {name} | {rows} | {len(a)} | {a[:, 0].mean():+.2f} / "
            f"{np.abs(a[:, 0]).mean():.2f} | {a[:, 1].mean():+.3f} / {np.abs(a[:, 1]).mean():.3f}"
        )

    def turn(m: str) -> float:
        """How far φ turns towards the missing row, the mean of both sides: towards a missing
        left row is negative φ (CameraPose's yaw), towards a missing right row positive."""
        no_left = np.mean([e[0] for n in SCENARIOS for e in table[(m, n, "no left")]])
        no_right = np.mean([e[0] for n in SCENARIOS for e in table[(m, n, "no right")]])
        return float(no_right - no_left) / 2

    def d_one_row(m: str) -> float:
        return float(
            np.mean(
                [
                    abs(e[1])
                    for n in SCENARIOS
                    for r in ("no left", "no right")
                    for e in table[(m, n, r)]
                ]
            )
        )

    for m in models:
        print(f"{m}: φ turned towards the missing row by {turn(m):+.2f}°, d L1 {d_one_row(m):.3f}")
    # why the agent does not follow one row on sim-0.2's network: it bends towards the gap
    assert turn("shipped main") > 1.5
    for who in ("shipped", "candidate"):
        if f"{who} package" not in models or not _one_row_trusted(models[f"{who} package"]):
            continue
        # what the agent follows one row on: far less turn than the main network's, d within
        # a twentieth of the lane (about 4 cm) with one row
        assert abs(turn(f"{who} package")) < 0.5 * turn("shipped main")
        assert d_one_row(f"{who} package") < 0.05


def _one_row_trusted(model: tuple) -> bool:  # type: ignore[type-arg]
    """Whether the agent follows one row on a package's results: it has a one-row network,
    or its network declares `model pack --one-row`."""
    from cropfollow.modelpack import load_public_key, open_package

    path, key, _ = model
    m = open_package(path, [load_public_key(key)]).manifest
    return m.one_row_network is not None or m.training.get("one_row") is True
