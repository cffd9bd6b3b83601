"""The updater's words on the fleet link: a ``deploy_model`` command's arguments become a
``Deploy``, an ``UpdateReport`` becomes the ``update_state`` body the server's rollouts read
(``cropfollow.messages``)."""

from __future__ import annotations

from cropfollow.messages import MAX_TEXT_CHARS, DeployModelArgs, UpdateStateBody
from robot_agent.updater.journal import Deploy
from robot_agent.updater.machine import UpdateReport


def deploy_from_command(args: DeployModelArgs, command_id: str | None = None) -> Deploy:
    return Deploy(
        version=args.version,
        sha256=args.sha256,
        bytes=args.bytes,
        url=args.url,
        rollout_id=args.rollout_id,
        generation=args.generation,
        rollback=args.rollback,
        command_id=command_id,
    )


def update_state_body(r: UpdateReport) -> UpdateStateBody:
    return UpdateStateBody(
        version=r.version,
        state=r.state,  # type: ignore[arg-type]  # one of ota_types.UpdateState
        rollout_id=r.rollout_id,
        generation=r.generation,
        command_id=r.command_id,
        # an exception's text can run long; the wire keeps a paragraph, the journal all of it
        detail=r.detail[:MAX_TEXT_CHARS],
        bytes_done=r.bytes_done,
        bytes_total=r.bytes_total,
        previous_version=r.previous_version,
        rollback=r.rollback,
    )
