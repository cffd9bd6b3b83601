"""Schemathesis against the OpenAPI schema: generated requests, as an admin, never get a 5xx,
and every 2xx answer conforms to its documented response model (the tablet's contract).

Each operation gets hypothesis-generated cases from the schema (paths, queries, bodies).
The stream is left out (an accepted stream stays open; test_stream reads it)."""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import response_schema_conformance

from tests.fleet import Fleet

EXAMPLES = 10  # per operation; ~40 operations, a few seconds each


def test_no_server_errors(fleet: Fleet) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", fleet.client.app)
    checked, answered, errors = 0, 0, []
    for result in schema.get_all_operations():
        op = result.ok()
        if op.path.endswith("/stream"):
            continue

        @given(case=op.as_strategy())
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def run(case) -> None:  # type: ignore[no-untyped-def]
            nonlocal answered
            r = case.call(headers=fleet.auth("admin"))
            if r.status_code >= 500:
                errors.append(f"{case.method} {case.path}: {r.status_code} {r.text[:200]}")
            elif r.status_code < 300:
                answered += 1
                try:
                    case.validate_response(r, checks=[response_schema_conformance])
                except Exception as exc:  # schemathesis raises its own failure groups
                    errors.append(f"{case.method} {case.path}: {r.status_code} {exc}"[:500])

        run()
        checked += 1
    assert checked >= 35 and answered >= 50  # enough 2xx answers to check their schemas
    assert not errors, "\n".join(errors[:20])
