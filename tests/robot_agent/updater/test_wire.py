"""The updater's deploys and reports against the wire's own models."""

from __future__ import annotations

from cropfollow.messages import DeployModelArgs, UpdateStateBody
from robot_agent.ota_types import UPDATE_STATES
from robot_agent.updater import UpdateReport
from robot_agent.updater.wire import deploy_from_command, update_state_body


def test_a_deploy_command_becomes_a_deploy_and_a_report_a_valid_body() -> None:
    args = DeployModelArgs(
        version="sim-0.3",
        sha256="a" * 64,
        bytes=1234,
        url="/api/v1/models/sim-0.3/download",
        rollout_id=4,
        generation=9,
        rollback=True,
    )
    d = deploy_from_command(args, "cmd-1")
    assert (d.version, d.generation, d.rollback, d.command_id) == ("sim-0.3", 9, True, "cmd-1")
    for state in UPDATE_STATES:
        r = UpdateReport(
            "sim-0.3", d.sha256, 4, 9, state, "why", 12, 1234, "sim-0.2", True, "cmd-1"
        )
        body = update_state_body(r)
        assert UpdateStateBody.model_validate_json(body.model_dump_json()) == body
        assert (body.state, body.previous_version, body.command_id) == (state, "sim-0.2", "cmd-1")
    # the report an unreadable journal gives has no deploy behind it: still a valid body
    assert update_state_body(UpdateReport("unknown", "0" * 64, None, None, "failed", "x", 0, 0))
    long = UpdateReport("v", "0" * 64, None, None, "failed", "x" * 5000, 0, 10)
    assert len(update_state_body(long).detail) == 2000
