"""Shared test configuration.

Fixtures for every test package: ``servo_artifact`` (a stabilizing servo for the loop
tests) and ``short_scenario`` (8 s, one step per axis). Helpers shared between packages
are in ``tests/support/`` (imported as ``support``).

BLAS is limited to one thread for the whole suite: the matrices here are small and
OpenBLAS threading only adds contention on these 2-core machines.
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

from threadpoolctl import threadpool_limits

threadpool_limits(1)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def servo_artifact(tmp_path_factory) -> Path:
    """A stabilizing servo for the loop tests (the reference LQI servo of
    trms_hil.design.lqi on the NDI design model, discretized at 10 ms): the loop tests
    check the service's behaviour, not the MOI design."""
    from sim.model import TRMSParams
    from trms_hil.control.artifact import save_artifact
    from trms_hil.control.ndi import ndi_design_model
    from trms_hil.design.lqi import lqi_artifact

    path = tmp_path_factory.mktemp("ctrl") / "servo.json"
    # designed for the nominal parameters: the service checks the artifact's plant_hash
    art = lqi_artifact(ndi_design_model(), 0.01).replace(plant_hash=TRMSParams().hash())
    save_artifact(art, path)
    return path


@pytest.fixture(scope="session")
def short_scenario(tmp_path_factory) -> Path:
    """8 s: a pitch step at 1 s and a yaw step at 4 s (lockstep runs take ~0.5 s)."""
    path = tmp_path_factory.mktemp("sc") / "short.toml"
    path.write_text(
        """
[scenario]
name = "short"
duration_s = 8.0
rate_hz = 100.0
seed = 5
[reference.pitch]
times_s = [1.0]
values_rad = [0.2]
[reference.yaw]
times_s = [4.0]
values_rad = [0.4]
[sensors]
noise_std_rad = [0.0003, 0.0003]
"""
    )
    return path
