"""Helpers shared by the test packages (imported as ``support``: tests/ is on the
pytest path, see pyproject.toml)."""
