"""The wire types' bounds: every string and object a robot sends is bounded, numbers are
finite, and the largest envelope fits the size every batch limit is built from."""

from __future__ import annotations

import re
import typing
from datetime import UTC, datetime

import pytest
from pydantic import BaseModel, ValidationError

from cropfollow import messages as m

UP_MODELS = (m.Hello, m.Batch, m.Envelope, *typing.get_args(typing.get_args(m.Body)[0]))


def _bounded_pattern(pattern: str | None) -> bool:
    """An anchored pattern without an open-ended repeat (outside a character class)."""
    if not pattern or not (pattern.startswith("^") and pattern.endswith("$")):
        return False
    return re.search(r"[*+]|\{\d+,\}", re.sub(r"\[[^\]]*\]", "", pattern)) is None


def _unbounded_strings(schema: object, where: str = "") -> list[str]:
    """Places in a JSON schema where any string of any length would validate."""
    out = []
    if isinstance(schema, dict):
        bounded = {"maxLength", "enum", "const", "format"} & set(schema) or _bounded_pattern(
            schema.get("pattern")
        )
        if schema.get("type") == "string" and not bounded:
            out.append(where)
        for key, value in schema.items():
            out += _unbounded_strings(value, f"{where}.{key}")
    elif isinstance(schema, list):
        for i, value in enumerate(schema):
            out += _unbounded_strings(value, f"{where}[{i}]")
    return out


@pytest.mark.parametrize("model", UP_MODELS, ids=lambda c: c.__name__)
def test_every_string_a_robot_sends_has_a_bound(model: type[BaseModel]) -> None:
    assert _unbounded_strings(model.model_json_schema()) == []


def _at(body: BaseModel) -> m.Envelope:
    return m.Envelope(seq=m.MAX_INT64, time_utc=datetime.now(UTC), body=body)


def test_the_largest_envelopes_fit_max_envelope_bytes() -> None:
    escaped = "\x01" * m.MAX_TEXT_CHARS  # JSON writes each as \u0001: 6 bytes
    label, ident = "\x01" * m.MAX_LABEL_CHARS, "\x01" * m.MAX_ID_CHARS
    detail = {"k": "x" * (m.MAX_OBJECT_BYTES - 10)}
    largest = [
        m.EventBody(name=label, level="warning", detail=detail),
        m.InterventionBody(
            run_id=ident, distance_along_row_m=m.MAX_DISTANCE_M, cause="other", note=escaped
        ),
        m.CommandAckBody(command_id=ident, state="rejected", detail=escaped),
        m.StatusBody(
            mode="updating",
            run_id=ident,
            model_version=label,
            target_model_version=label,
            agent_version=label,
            outbox_depth=m.MAX_INT64,
        ),
    ]
    sizes = [len(_at(b).model_dump_json()) for b in largest]
    assert max(sizes) <= m.MAX_ENVELOPE_BYTES, sizes
    batch = m.Batch(messages=[_at(largest[0])] * m.MAX_BATCH)
    assert len(batch.model_dump_json()) <= m.MAX_BATCH_BYTES == m.MAX_FRAME_BYTES


@pytest.mark.parametrize(
    "frame",
    [
        '{"type": "hello", "protocol": 1, "agent_version": "%s"}' % ("v" * 201),
        '{"type": "batch", "messages": [{"seq": 9223372036854775808, "time_utc": '
        '"2026-12-13T10:00:00Z", "body": {"kind": "status", "mode": "idle"}}]}',
        '{"type": "batch", "messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
        '"body": {"kind": "telemetry", "speed_mps": 1e999}}]}',
        '{"type": "batch", "messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
        '"body": {"kind": "telemetry", "heading_deg": NaN}}]}',
        '{"type": "batch", "messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
        '"body": {"kind": "event", "name": "x", "detail": {"a": "%s"}}}]}' % ("x" * 9000),
        '{"type": "batch", "messages": [{"seq": 1, "time_utc": "2026-12-13T10:00:00Z", '
        '"body": {"kind": "run_ended", "run_id": "r", "distance_driven_m": 1e308, '
        '"end_reason": "completed"}}]}',
    ],
    ids=["agent_version", "seq", "infinity", "nan", "detail", "distance"],
)
def test_out_of_bounds_frames_do_not_validate(frame: str) -> None:
    with pytest.raises(ValidationError):
        m.up_adapter().validate_json(frame)


def test_event_detail_and_command_args_hold_plain_finite_json() -> None:
    with pytest.raises(ValidationError, match="NaN or infinity"):
        m.EventBody(name="x", detail={"nested": [1.0, float("nan")]})
    with pytest.raises(ValidationError, match="at most 8192"):
        m.Command(id="c", name="estop", args={"a": "x" * 9000}, issued_utc=datetime.now(UTC))


@pytest.mark.parametrize("version", ["sim-0.2", "1.2.3-rc.1+build.5", "v1", "A_b"])
def test_safe_versions_pass(version: str) -> None:
    assert m.check_version(version) == version


@pytest.mark.parametrize(
    "version", ["../../etc/passwd", "a/b", "v1\r\nX: y", "a..b", ".x", "-x", "", "x" * 65, "a b"]
)
def test_unsafe_versions_are_refused(version: str) -> None:
    with pytest.raises(ValueError, match="is not allowed"):
        m.check_version(version)
