"""Rate-feedback artifacts for the tests: the shipped rate controller's path and an
angle-only artifact widened by zero rate columns."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from trms_hil.control.artifact import ControllerArtifact
from trms_hil.runtime.session import DEFAULT_CONTROLLER

RATE_CONTROLLER = Path(DEFAULT_CONTROLLER).with_name("moi_rate.json")


def with_zero_rate_columns(art: ControllerArtifact) -> ControllerArtifact:
    """``art`` with B, D widened by two zero columns (the rates: e = [r; y; θ̇, φ̇]) and the
    design plant's outputs [θ, φ] extended to [θ, φ, θ̇, φ̇] (states 1 and 3 of the NDI
    design model [θ, θ̇, φ, φ̇, τ1, τ2])."""
    n = art.A.shape[0]
    dp = art.design_plant
    Cr = np.zeros((2, dp.A.shape[0]))
    Cr[0, 1] = Cr[1, 3] = 1.0
    plant = dataclasses.replace(dp, C=np.vstack([dp.C, Cr]), D=np.vstack([dp.D, np.zeros((2, 2))]))
    return dataclasses.replace(
        art,
        B=np.hstack([art.B, np.zeros((n, 2))]),
        D=np.hstack([art.D, np.zeros((2, 2))]),
        design_plant=plant,
    )
