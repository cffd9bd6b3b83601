from tests.fleet import fleet, live  # noqa: F401 — the fixtures these tests use
