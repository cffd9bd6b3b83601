"""The fleet demo's rollout of a second model version, as a fleet manager does it through the
API: upload the package, start a rollout with the first robot as the canary and the others
as the second stage, and keep the robots driving rows while each robot's updater downloads,
verifies, self-tests, shadows, activates between rows and watches the new model on
probation; then print what every robot's updater went through and how the rollout ended.

The robots are the simulator's, each with the real agent and the real updater
(``robot_agent.ota``); only the updater's watch lengths are shortened to fit the demo's short
rows (``DEMO_SHADOW``, ``DEMO_PROBATION``), and printed as such.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robot_agent.probation import ProbationConfig
from robot_agent.shadow import ShadowThresholds

# A robot's defaults are 900 frames and 30 m of shadow, 50 m and 5 minutes of probation
# (docs/ota.md); the demo's rows are 20–30 m, so it watches one row of each.
DEMO_SHADOW = ShadowThresholds(min_frames=150, min_distance_m=8.0)
DEMO_PROBATION = ProbationConfig(min_distance_m=10.0, min_duration_s=10.0, window_frames=100)
# The rollout's own end states (app.schemas.rollouts.RolloutState).
ROLLOUT_FINAL = frozenset({"completed", "halted", "aborted", "rolled_back"})
# Updater states in which the robot must stay idle for the updater to go on: downloads wait
# for no run, activation for the robot between rows.
WAITS_FOR_IDLE = frozenset(
    {"offered", "deferred", "downloading", "downloaded", "verifying", "staged", "self_test",
     "activating"}
)  # fmt: skip
ROLLOUT_TIMEOUT_S = 900.0


@dataclass(frozen=True)
class DemoRollout:
    """A second model version to roll out: canary robot first, then the rest."""

    package: Path
    key: Path  # its signer's public key: the demo's server and robots trust it
    shadow: ShadowThresholds = field(default_factory=lambda: DEMO_SHADOW)
    probation: ProbationConfig = field(default_factory=lambda: DEMO_PROBATION)

    def __post_init__(self) -> None:
        for what, path in (("package", self.package), ("key", self.key)):
            if not path.is_file():
                raise ValueError(
                    f"--rollout {what} {path} does not exist (make one with `cropfollow model "
                    "pack`; make demo shows how)"
                )


def waits_for_idle(part: dict[str, Any]) -> bool:
    """Whether a robot whose part in the rollout (``GET /rollouts/{id}``'s robot) is PART
    must not start a row now."""
    if part["state"] != "deploying":
        return False
    latest = part["update"]
    if latest is None:
        return True  # the deploy is on its way: downloads wait for no run
    if latest["state"] == "shadow":
        # the shadow passed: it activates as soon as the robot is idle (robot_agent.updater)
        return latest["detail"].startswith("passed")
    return latest["state"] in WAITS_FOR_IDLE


@dataclass
class RolloutWatch:
    """Follows a rollout through the API and logs each robot's updater state as it changes."""

    get: Callable[[str], Any]
    log: Callable[[str], None]
    rollout_id: int = 0
    seen: dict[int, str] = field(default_factory=dict)

    def poll(self) -> dict[str, Any]:
        """The rollout now; logs what changed."""
        rollout = self.get(f"/rollouts/{self.rollout_id}")
        for part in rollout["robots"]:
            latest, name = part["update"], part["name"]
            if latest is None:
                continue
            shown = latest["state"]
            if latest["state"] == "downloading" and latest.get("bytes_total"):
                shown += f" {latest['bytes_done'] or 0}/{latest['bytes_total']} bytes"
            if self.seen.get(part["robot_id"]) != shown:
                self.seen[part["robot_id"]] = shown
                detail = f": {latest['detail']}" if latest["detail"] else ""
                self.log(f"  {name}: {shown}{detail}")
        return rollout

    def history(self, robot_id: int) -> list[str]:
        """The states this robot's updater reached for the rollout's deploy, oldest first."""
        parts = self.get(f"/rollouts/{self.rollout_id}")["robots"]
        generation = next(p["generation"] for p in parts if p["robot_id"] == robot_id)
        rows = self.get(f"/robots/{robot_id}/updater")["history"]
        states = [h["state"] for h in reversed(rows) if h["generation"] == generation]
        return [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]


def start(post: Callable[[str, dict[str, Any]], Any], version: str, ids: list[int]) -> int:
    """A rollout of VERSION: the first robot is the canary, the others the second stage."""
    stages = [ids[:1], ids[1:]] if len(ids) > 1 else [ids]
    return int(post("/rollouts", {"version": version, "stages": stages, "max_failures": 0})["id"])


def wait_until_final(
    watch: RolloutWatch, drive: Callable[[Callable[[int], bool]], None], poll_s: float = 0.5
) -> dict[str, Any]:
    """Keep the robots driving (``drive(may_start)`` starts a row on each idle robot that
    may start one) until the rollout ends; returns it."""
    deadline = time.monotonic() + ROLLOUT_TIMEOUT_S
    while True:
        rollout = watch.poll()
        if rollout["state"] in ROLLOUT_FINAL:
            return rollout
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"the rollout did not end in {ROLLOUT_TIMEOUT_S:.0f} s (state {rollout['state']})"
            )
        held = {p["robot_id"] for p in rollout["robots"] if waits_for_idle(p)}
        drive(lambda robot_id, held=held: robot_id not in held)
        time.sleep(poll_s)
