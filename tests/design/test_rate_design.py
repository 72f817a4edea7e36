"""The rate-feedback controller moi_rate.json (docs/design.md, "Rate feedback (session
6)"): its input disk margins by an independent python-control computation, and
tools/rate_design.py rebuilds it exactly.

The independent loop is built with python-control only: ``c2d`` (ZOH) of
``sim.model.linearize`` with all six states as outputs, the NDI linearized by hand
(``test_margins._ndi_gains``) and the artifact's feedback columns [Ky_angle Ky_rate]
reading [θ, φ, θ̇, φ̇] = states 0, 2, 1, 3; K's rate columns read the same measured rates
as the NDI. Golden values: α input 0.682 (simultaneous = u1's loop), u2's loop 0.886, as
``trms-hil analyze`` and the spike's report (REPORT.md of branch rate-spike) give.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_margins import _grid, _ndi_gains, _siso

import control as ct
from sim.model import TRMSParams, linearize
from support.rate import RATE_CONTROLLER
from trms_hil.control.artifact import load_artifact
from trms_hil.design import margins as M

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def art():  # type: ignore[no-untyped-def]
    return load_artifact(RATE_CONTROLLER)


def _ct_input_loop(art):  # type: ignore[no-untyped-def]
    p = TRMSParams()
    Ts = art.Ts
    lin = linearize(p)
    P = ct.c2d(ct.ss(lin.A, lin.B, np.eye(6), np.zeros((6, 2))), Ts, "zoh")
    Nv, Nx = _ndi_gains(p)
    Ky = ct.ss(art.A, art.B[:, 2:], art.C, art.D[:, 2:], Ts)  # [θ, φ, θ̇, φ̇] -> v
    Cm = np.zeros((4, 6))
    Cm[0, 0] = Cm[1, 2] = Cm[2, 1] = Cm[3, 3] = 1.0

    def g(Dm: np.ndarray) -> ct.StateSpace:
        return ct.ss([], [], [], Dm, Ts)

    return -(g(Nv) * Ky * g(Cm) + g(Nx)) * P


def test_input_disk_margins_agree_with_python_control(art) -> None:  # type: ignore[no-untyped-def]
    assert art.B.shape[1] == 6
    rob = M.robustness(art, delay_margins=False, sensor=False)
    L = _ct_input_loop(art)
    w = _grid(art.Ts)
    alpha, _, _ = ct.disk_margins(L, w)
    mine = rob.simultaneous_at("input").alpha
    assert mine == pytest.approx(float(np.min(alpha)), rel=2e-4)
    assert mine == pytest.approx(0.682, abs=5e-4)
    for i, (name, golden) in enumerate((("u1", 0.682), ("u2", 0.886))):
        a_i, _, _ = ct.disk_margins(_siso(L, i), w)
        assert rob.channel("input", name).disk_alpha == pytest.approx(float(np.min(a_i)), rel=2e-4)
        assert rob.channel("input", name).disk_alpha == pytest.approx(golden, abs=5e-4)


def test_rate_design_tool_rebuilds_the_shipped_artifact() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "rate_design.py"), "--check",
                        str(RATE_CONTROLLER)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "matrices moved 0 (relative)" in r.stdout
