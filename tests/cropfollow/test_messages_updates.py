"""The model updater's wire types: UpdateStateBody round trips in a batch, and
DeployModelArgs' appended fields keep an older client's deploy valid."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import pytest
from pydantic import ValidationError

from cropfollow import messages as m


def test_an_update_state_round_trips_in_a_batch() -> None:
    body = m.UpdateStateBody(
        version="sim-0.2",
        state="downloading",
        rollout_id=3,
        generation=7,
        command_id="c" * 32,
        detail="resumed at byte 4096",
        bytes_done=4096,
        bytes_total=10240,
        previous_version="sim-0.1",
    )
    batch = m.Batch(messages=[m.Envelope(seq=1, time_utc=datetime.now(UTC), body=body)])
    back = m.up_adapter().validate_json(batch.model_dump_json())
    assert isinstance(back, m.Batch)
    assert back.messages[0].body == body
    assert json.loads(batch.model_dump_json())["messages"][0]["body"]["kind"] == "update_state"


def _frame(body: dict) -> str:
    return json.dumps(
        {
            "type": "batch",
            "messages": [{"seq": 1, "time_utc": "2026-12-16T10:00:00Z", "body": body}],
        }
    )


def test_the_smallest_update_state_validates() -> None:
    frame = m.up_adapter().validate_json(
        _frame({"kind": "update_state", "version": "v2", "state": "committed"})
    )
    body = frame.messages[0].body  # type: ignore[union-attr]
    assert isinstance(body, m.UpdateStateBody)
    assert (body.generation, body.rollout_id, body.bytes_done, body.rollback) == (
        None,
        None,
        None,
        False,
    )


@pytest.mark.parametrize(
    "body",
    [
        {"kind": "update_state", "version": "v2", "state": "installed"},  # not an updater state
        {"kind": "update_state", "version": "v2", "state": "rolled back"},
        {"kind": "update_state", "version": "", "state": "offered"},
        {"kind": "update_state", "version": "v2", "state": "downloading", "bytes_done": -1},
        {"kind": "update_state", "version": "v2", "state": "offered", "generation": 0},
        {"kind": "update_state", "version": "v2", "state": "offered", "surprise": 1},
        {"kind": "update_state", "version": "v2", "state": "failed", "detail": "x" * 2001},
    ],
    ids=["unknown-state", "spaced-state", "no-version", "negative-bytes", "generation-0",
         "extra-field", "long-detail"],
)  # fmt: skip
def test_a_malformed_update_state_is_refused(body: dict) -> None:
    with pytest.raises(ValidationError):
        m.up_adapter().validate_json(_frame(body))


def test_more_bytes_done_than_the_total_is_refused_with_the_reason() -> None:
    with pytest.raises(ValidationError, match=r"bytes_done \(11\) is more than bytes_total \(10\)"):
        m.UpdateStateBody(version="v2", state="downloading", bytes_done=11, bytes_total=10)


OLD_DEPLOY = {  # a deploy_model's args as a server of before generations wrote them
    "version": "sim-0.2",
    "sha256": "a" * 64,
    "bytes": 1234,
    "url": "/api/v1/models/sim-0.2/download",
    "rollout_id": 1,
}


def test_an_old_clients_deploy_args_still_validate_with_the_defaults() -> None:
    args = m.DeployModelArgs.model_validate(OLD_DEPLOY)
    assert (args.generation, args.rollback) == (None, False)
    # and the new fields round trip
    new = m.DeployModelArgs(**OLD_DEPLOY, generation=5, rollback=True)
    assert m.DeployModelArgs.model_validate_json(new.model_dump_json()) == new
    with pytest.raises(ValidationError):
        m.DeployModelArgs(**OLD_DEPLOY, generation=0)


def test_the_largest_update_state_fits_an_envelope() -> None:
    escaped = "\x01"  # JSON writes it as \u0001: 6 bytes, the worst a character costs
    body = m.UpdateStateBody(
        version=escaped * m.MAX_LABEL_CHARS,
        state="rolled_back",
        rollout_id=m.MAX_INT64,
        generation=m.MAX_INT64,
        command_id=escaped * m.MAX_ID_CHARS,
        detail=escaped * m.MAX_TEXT_CHARS,
        bytes_done=m.MAX_INT64,
        bytes_total=m.MAX_INT64,
        previous_version=escaped * m.MAX_LABEL_CHARS,
        rollback=True,
    )
    envelope = m.Envelope(seq=m.MAX_INT64, time_utc=datetime.now(UTC), body=body)
    assert len(envelope.model_dump_json()) <= m.MAX_ENVELOPE_BYTES
