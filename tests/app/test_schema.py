"""Schemathesis against the OpenAPI schema: generated requests, as an admin, never get a 5xx,
and every 2xx answer conforms to its documented response model (the tablet's contract).

Each operation gets hypothesis-generated cases from the schema (paths, queries, bodies).
The stream is left out (an accepted stream stays open; test_stream reads it)."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import response_schema_conformance

from tests.fleet import Fleet

# Cases per operation (~40 operations): a quick pass in `make test`, a deeper one in `make bench`.
QUICK_EXAMPLES, DEEP_EXAMPLES = 5, 40


@pytest.mark.parametrize(
    "examples", [QUICK_EXAMPLES, pytest.param(DEEP_EXAMPLES, marks=pytest.mark.slow)]
)
def test_no_server_errors(fleet: Fleet, examples: int) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", fleet.client.app)
    checked, answered, errors = 0, 0, []
    for result in schema.get_all_operations():
        op = result.ok()
        if op.path.endswith("/stream"):
            continue
        if op.path.endswith("/auth/logout"):  # it would revoke the admin token used below
            continue  # (tests/app/test_logins.py calls it)

        @given(case=op.as_strategy())
        @settings(
            max_examples=examples,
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
    # enough 2xx answers to check their schemas
    assert checked >= 35 and answered >= 5 * examples
    assert not errors, "\n".join(errors[:20])
