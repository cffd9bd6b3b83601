"""The words the robot's model updater and the checks it runs share (DESIGN.md, "Model
packages and OTA"): the updater's states and a check's verdict.

The updater (``robot_agent.updater``) journals and reports these states; the shadow check
(``robot_agent.shadow``) and the probation watch (``robot_agent.probation``) answer with a
Verdict; the server's rollouts read the same states off the wire
(``cropfollow.messages.UpdateStateBody``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

UpdateState = Literal[
    "offered",
    "deferred",  # a run is active: the deploy waits for it to end
    "downloading",
    "downloaded",
    "verifying",
    "staged",
    "self_test",
    "shadow",
    "activating",
    "probation",
    "committed",
    "failed",
    "rolled_back",
    "cancelled",
]
# The states a deploy ends in; every other state is in progress.
FINAL_STATES: frozenset[str] = frozenset({"committed", "failed", "rolled_back", "cancelled"})
UPDATE_STATES: tuple[str, ...] = UpdateState.__args__  # type: ignore[attr-defined]

VerdictState = Literal["pending", "pass", "fail"]


@dataclass(frozen=True)
class Verdict:
    """A check's answer so far: still watching, passed, or failed with the reason (written
    for the person who reads it on the tablet: what was measured against which threshold)."""

    state: VerdictState
    reason: str = ""

    @property
    def done(self) -> bool:
        return self.state != "pending"
