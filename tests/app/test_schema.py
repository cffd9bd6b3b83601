"""Schemathesis against the OpenAPI schema: generated requests, as an admin, never get a 5xx.

Each operation gets hypothesis-generated cases from the schema (paths, queries, bodies).
The stream is left out (an accepted stream stays open; test_stream reads it)."""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings

from tests.fleet import Fleet

EXAMPLES = 10  # per operation; ~40 operations, a few seconds each


def test_no_server_errors(fleet: Fleet) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", fleet.client.app)
    checked, errors = 0, []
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
            r = case.call(headers=fleet.auth("admin"))
            if r.status_code >= 500:
                errors.append(f"{case.method} {case.path}: {r.status_code} {r.text[:200]}")

        run()
        checked += 1
    assert checked >= 35
    assert not errors, "\n".join(errors[:20])
