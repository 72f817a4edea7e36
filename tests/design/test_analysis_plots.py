"""The design/analysis figures (trms_hil.design.analysis.plot_artifact, issue 12 item 6):
crossover marks checked against a closed form, the step plot's runtime loop against the
design loop, and the files written."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from trms_hil.control.artifact import load_artifact
from trms_hil.design import analysis as A
from trms_hil.design.loops import linear_step_response

CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"


def test_crossover_of_a_known_loop() -> None:
    """|10/(jω(jω+1))| = 1 at ω² = (−1 + sqrt(401))/2 (solved by hand)."""
    w = np.logspace(-2, 2, 4000)
    db = 20 * np.log10(np.abs(10.0 / (1j * w * (1j * w + 1.0))))
    (wc,) = A._crossovers_rad_s(w, db)
    assert wc == pytest.approx(math.sqrt((-1 + math.sqrt(401)) / 2), rel=1e-4)


def test_settling_helper() -> None:
    t = np.arange(100) * 0.01
    y = 1.0 - np.exp(-t / 0.1)  # enters the 2 % band at t = 0.1·ln 50 = 0.391 s
    assert A._settling_s(t, y, 1.0, 0.02) == pytest.approx(0.40, abs=1e-12)
    assert A._settling_s(t, np.zeros(100), 1.0, 0.02) == math.inf


def test_runtime_step_matches_the_design_loop() -> None:
    """The step plot simulates the loop the runtime closes (NDI linearized, nominal plant);
    for the nominal plant it equals the artifact's design loop up to the sampling of the
    NDI's own feedback (module docstring of trms_hil.design.margins)."""
    art = load_artifact(CONTROLLERS / "moi.json", expected_Ts=0.01)
    for axis, amp in ((0, 0.2), (1, 0.4)):
        _t, y, u = A._runtime_step(art, axis, amp, 4.0)
        ref = linear_step_response(art, 4.0, axis, amp)
        # 0.5 % of the step: the 2-DOF MOI (issue 10) drives the NDI's gravity term along the
        # feedforward trajectory, whose sampling moves the pitch step by up to 0.38 %
        np.testing.assert_allclose(y, ref.y, atol=5e-3 * amp)
        assert abs(y[-1, axis] - amp) < 0.02 * amp
        assert u.shape == (400, 2) and np.max(np.abs(u)) > 0
