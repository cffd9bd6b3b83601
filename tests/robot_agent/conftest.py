from tests.fleet import fleet  # noqa: F401 — the link tests talk to a real server
