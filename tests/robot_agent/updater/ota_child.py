"""The updater as a robot process runs it, for the kill tests (test_faults.py): started in a
child process, killed with SIGKILL at random points, started again on the same folder."""

from __future__ import annotations

import json
import time
from pathlib import Path

from cropfollow.modelpack import load_public_key
from robot_agent.ota_types import Verdict
from robot_agent.perception import Perception
from robot_agent.updater import Candidate, Deploy, Updater, UpdaterConfig, UpdateReport

STEP_S = 0.001  # the agent's loop, faster than a robot's so that a deploy takes ~0.2 s


class AfterSteps:
    """Passes after ``steps`` questions (a shadow check or probation watch on live frames)."""

    def __init__(self, steps: int) -> None:
        self.left = steps

    def verdict(self) -> Verdict:
        self.left -= 1
        return Verdict("pending") if self.left > 0 else Verdict("pass", "watched")


def run_updater(
    root: str, base_url: str, robot_key: str, public_key: str, deploy: dict, probation_steps: int
) -> None:
    """Offer ``deploy`` (again: the same deploy is one) and step until it ends."""
    log = Path(root) / "reports.jsonl"

    def report(r: UpdateReport) -> None:
        with log.open("a") as f:
            line = {"version": r.version, "state": r.state, "detail": r.detail, "t": time.time()}
            f.write(json.dumps(line) + "\n")

    def activate(c: Candidate) -> None:
        Perception(c.package, threads=1)  # what the agent does: load it, smoke test

    u = Updater(
        Path(root),
        base_url=base_url,
        robot_key=robot_key,
        trusted_keys=[load_public_key(Path(public_key))],
        report=report,
        run_active=lambda: False,
        can_activate=lambda: True,
        start_shadow=lambda c: AfterSteps(3),
        start_probation=lambda c: AfterSteps(probation_steps),
        on_activate=activate,
        config=UpdaterConfig(retry_backoff_s=0.01, progress_every_s=0.0),
    )
    u.offer(Deploy.from_dict(deploy))
    while True:
        u.step()
        if not u.busy:
            break
        u.wait_worker(STEP_S)
        time.sleep(STEP_S)
    u.close()
