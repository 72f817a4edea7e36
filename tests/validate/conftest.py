"""Fixtures of the validation tests: the service tests' controller artifact."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "service_conftest", Path(__file__).resolve().parents[1] / "service" / "conftest.py"
)
assert _spec is not None and _spec.loader is not None
_service = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_service)

servo_artifact = _service.servo_artifact
short_scenario = _service.short_scenario
