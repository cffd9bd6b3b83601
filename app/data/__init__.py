"""Data files of the server (package data)."""
