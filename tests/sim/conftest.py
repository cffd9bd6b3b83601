from tests.fleet import fleet  # noqa: F401 — the simulated robot works for a real server
