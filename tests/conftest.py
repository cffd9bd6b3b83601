"""Fixtures every test package may use, registered once as a plugin (not re-exported)."""

pytest_plugins = ("tests.fleet",)
