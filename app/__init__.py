"""The fleet server: FastAPI app, SQLite storage, auth, robot link, metrics, registry.

Imports ``cropfollow`` only; never robot_agent, torch or sim (DESIGN.md). Built in issue 6.
"""
