"""The fleet server: FastAPI over SQLite (DESIGN.md, "The fleet server")."""
