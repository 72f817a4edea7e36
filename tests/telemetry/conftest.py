"""Fixtures of the telemetry tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from telemetry_helpers import scenario_run, write_run


@pytest.fixture(scope="session")
def scenario_signals() -> dict[str, np.ndarray]:
    return scenario_run()


@pytest.fixture(scope="session")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory, scenario_signals) -> Path:
    d = tmp_path_factory.mktemp("run")
    write_run(d, scenario_signals)
    return d
