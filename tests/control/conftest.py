"""Shared fixtures of the control tests: nominal params and the reference LQI servo."""

from __future__ import annotations

import pytest

from sim.model import TRMSParams
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.control.ndi import linear_design_model, ndi_design_model
from trms_hil.design.lqi import lqi_artifact


@pytest.fixture(scope="session")
def params() -> TRMSParams:
    return TRMSParams()


@pytest.fixture(scope="session")
def lqi_ndi(params: TRMSParams) -> ControllerArtifact:
    """LQI servo designed on the NDI design model at 100 Hz."""
    return lqi_artifact(ndi_design_model(params), 0.01)


@pytest.fixture(scope="session")
def lqi_linear(params: TRMSParams) -> ControllerArtifact:
    """LQI servo designed on the plain linearization at the origin (no NDI)."""
    return lqi_artifact(linear_design_model(params), 0.01, structure="linear")
