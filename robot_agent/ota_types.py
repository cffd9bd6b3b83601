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

# The states are the wire's (the server's rollouts read them as the robot journals them);
# cropfollow may not import the robot's packages, so they are defined there, once.
from cropfollow.messages import FINAL_UPDATE_STATES as FINAL_STATES
from cropfollow.messages import UPDATE_STATES, UpdateState

__all__ = ["FINAL_STATES", "UPDATE_STATES", "UpdateState", "Verdict", "VerdictState"]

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
