"""The API's contracts as /openapi.json documents them: every answer has a schema a client can
be built on (the tablet app is), and the stream documents one message per topic."""

from __future__ import annotations

from typing import Any

from app.schemas.metrics import Group, MetricsGroup
from app.schemas.stream import TOPIC_MESSAGES
from app.services.broker import TOPICS
from cropfollow.stats import per_intervention
from tests.fleet import Fleet


def _resolve(schema: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        name = schema["$ref"].removeprefix("#/components/schemas/")
        schema = spec["components"]["schemas"][name]
    return schema


def _objects(schema: dict[str, Any], spec: dict[str, Any]) -> list[dict[str, Any]]:
    """The object schemas an answer may be: through $ref, arrays and unions."""
    schema = _resolve(schema, spec)
    if schema.get("type") == "array":
        return _objects(schema.get("items", {}), spec)
    for union in ("oneOf", "anyOf"):
        if union in schema:
            return [o for s in schema[union] for o in _objects(s, spec)]
    return [schema]


def _answers(spec: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (f"{method.upper()} {path} {code}", media, body.get("schema", {}))
        for path, ops in spec["paths"].items()
        for method, op in ops.items()
        for code, response in op["responses"].items()
        if code.startswith("2")
        for media, body in response.get("content", {"(none)": {}}).items()
    ]


def test_every_answer_documents_its_fields(fleet: Fleet) -> None:
    spec = fleet.client.get("/openapi.json").json()
    bare = []
    for where, media, schema in _answers(spec):
        if media in ("application/octet-stream", "image/jpeg"):  # packages; camera frames
            assert schema == {"type": "string", "format": "binary"}, where
            continue
        if where.endswith(" 204") and media == "(none)":
            continue  # No Content (logout): no body, so no fields to document
        assert media in ("application/json", "text/event-stream"), f"{where}: {media}"
        for obj in _objects(schema, spec):
            if not obj.get("properties"):
                bare.append(f"{where} ({media}): {obj or 'no schema'}")
    assert not bare, "answers without documented fields:\n" + "\n".join(bare)
    assert len(_answers(spec)) >= 39


def test_the_stream_documents_a_message_per_topic(fleet: Fleet) -> None:
    spec = fleet.client.get("/openapi.json").json()
    content = spec["paths"]["/api/v1/stream"]["get"]["responses"]["200"]["content"]
    schema = content["text/event-stream"]["schema"]
    assert set(schema) >= {"oneOf"} and "type" not in schema
    topics = set()
    for message in _objects(schema, spec):
        event = message["properties"]["event"]
        topics.add(event.get("const") or event["pattern"].removeprefix("^").partition(":")[0])
        data = message["properties"]["data"]
        assert all(o.get("properties") for o in _objects(data, spec)), message["title"]
    assert topics == {*TOPICS, "lagged", "closed"}  # lagged and closed: on every stream
    assert set(TOPIC_MESSAGES) == set(TOPICS)


def test_a_metrics_group_documents_every_group_key_and_statistic() -> None:
    """The metrics answer is filtered to its model's fields: nothing the statistics or a
    group key add may be dropped on the way out."""
    from typing import get_args

    stats = per_intervention(100.0, 2).as_dict()
    assert {*get_args(Group), "runs", *stats} == set(MetricsGroup.model_fields)
