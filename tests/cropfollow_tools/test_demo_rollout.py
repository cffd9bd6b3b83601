"""The fleet demo's rollout: which robots it leaves idle for their updater, what it refuses,
and (slow) the demo itself rolling a second version out canary first, then the rest."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cropfollow_tools.demo_rollout import DemoRollout, start, waits_for_idle


def _part(state: str, update: str | None = None, detail: str = "") -> dict[str, Any]:
    latest = None if update is None else {"state": update, "detail": detail}
    return {"robot_id": 1, "state": state, "update": latest}


@pytest.mark.parametrize(
    ("part", "waits"),
    [
        (_part("pending"), False),  # not its stage yet: it works on
        (_part("deploying"), True),  # the deploy is on its way: its download needs no run
        (_part("deploying", "deferred"), True),
        (_part("deploying", "downloading"), True),
        (_part("deploying", "self_test"), True),
        (_part("deploying", "shadow", "self-test passed: 2 test vectors reproduce"), False),
        (_part("deploying", "shadow", "passed: agrees; activates when the robot is idle"), True),
        (_part("deploying", "activating"), True),
        (_part("deploying", "probation"), False),  # probation needs metres
        (_part("installed", "committed"), False),
        (_part("failed", "rolled_back"), False),
    ],
)
def test_a_robot_is_left_idle_only_while_its_updater_needs_it_idle(
    part: dict[str, Any], waits: bool
) -> None:
    assert waits_for_idle(part) is waits


def test_the_first_robot_is_the_canary_stage() -> None:
    sent: list[dict[str, Any]] = []

    def post(path: str, body: dict[str, Any]) -> dict[str, Any]:
        sent.append(body)
        return {"id": 7}

    assert start(post, "v2", [4, 5, 6]) == 7
    assert sent == [{"version": "v2", "stages": [[4], [5, 6]], "max_failures": 0}]
    start(post, "v2", [4])
    assert sent[-1]["stages"] == [[4]]


def test_a_missing_package_or_key_says_how_to_make_one(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"does not exist .*model pack"):
        DemoRollout(tmp_path / "none.cfpkg", tmp_path / "none.pub")


@pytest.mark.slow  # two robots, five rows each with the model (and a candidate beside it)
def test_the_fleet_demo_rolls_a_second_version_out_canary_first_then_the_rest(
    tmp_path: Path,
) -> None:
    from cropfollow.modelpack import write_keypair
    from cropfollow_tools.fleet_demo import fleet_demo
    from tests.sim.test_ota_rollout import repack_shipped

    private, public = write_keypair(tmp_path / "keys", "demo")
    package = tmp_path / "t-2.cfpkg"
    package.write_bytes(repack_shipped(private, "t-2"))
    lines: list[str] = []
    metrics = fleet_demo(
        tmp_path / "fleet",
        robots=2,
        runs_per_robot=1,
        row_length_m=10.0,
        rollout=DemoRollout(package, public),
        log=lines.append,
    )
    text = "\n".join(lines)
    assert "rollout 1: completed" in text, text
    for name in ("sim-rover-1", "sim-rover-2"):
        path = next(line for line in lines if line.startswith(f"  {name}: ") and "→" in line)
        assert "shadow → activating → probation → committed; steers with t-2" in path, path
    # the canary committed before the second stage was offered the model
    canary = next(i for i, s in enumerate(lines) if s.startswith("  sim-rover-1: committed"))
    second = next(i for i, s in enumerate(lines) if s.startswith("  sim-rover-2: "))
    assert canary < second, text
    versions = {g["model_version"]: g for g in metrics["model_version"]}
    assert set(versions) == {"sim-0.4", "t-2"}
    # each robot drove its row after the rollout on t-2 (and probation's row too)
    assert versions["t-2"]["distance_m"] >= 2 * 2 * 10.0 - 1.0
