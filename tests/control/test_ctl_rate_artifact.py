"""Rate-feedback artifacts (e = [r; y; θ̇, φ̇]): the loader accepts 4 or 6 input columns
and refuses any other width with one line naming the file; the CLI says it in one line
and exits 2; the runtime Controller reads the measured rates into e."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.sensors import Measurement
from support.rate import RATE_CONTROLLER
from trms_hil.control.artifact import artifact_to_dict, load_artifact
from trms_hil.control.controller import Controller
from trms_hil.core.errors import ArtifactError


def _widened(n_in: int) -> dict:
    """moi_rate.json's dict with B and D cut or padded to ``n_in`` columns."""
    data = artifact_to_dict(load_artifact(RATE_CONTROLLER))
    for k in ("B", "D"):
        m = np.asarray(data[k], dtype=float)
        m = m[:, :n_in] if n_in <= m.shape[1] else np.hstack([m, np.zeros((m.shape[0], n_in - 6))])
        data[k] = m.tolist()
    return data


def test_the_shipped_rate_controller_loads_with_six_inputs() -> None:
    art = load_artifact(RATE_CONTROLLER, expected_Ts=0.01)
    assert art.B.shape == (27, 6) and art.D.shape == (2, 6)
    assert art.design_plant.C.shape == (4, 6)


@pytest.mark.parametrize("n_in", [5, 7])
def test_refuses_five_or_seven_input_columns(tmp_path: Path, n_in: int) -> None:
    path = tmp_path / "c.json"
    path.write_text(json.dumps(_widened(n_in)))
    with pytest.raises(ArtifactError, match=r"expected \(2, 4\) or \(2, 6\)") as info:
        load_artifact(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg and f"(2, {n_in})" in msg


def test_cli_refuses_a_five_input_artifact_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "c5.json"
    path.write_text(json.dumps(_widened(5)))
    r = subprocess.run([sys.executable, "-m", "trms_hil", "analyze", "--controller", str(path)],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "expected (2, 4) or (2, 6)" in lines[0]


def test_controller_reads_the_measured_rates() -> None:
    """Two measurements that differ only in the rates give outputs that differ by the
    rate columns of D (through the NDI's virtual input: v = C x + D e)."""
    art = load_artifact(RATE_CONTROLLER)
    ctl = Controller(art, saturation_v=1e9)
    assert ctl.n_e == 6
    m0 = Measurement(0.1, 0.05, 0.0, 0.0, 100.0, 50.0)
    m1 = Measurement(0.1, 0.05, 0.02, -0.01, 100.0, 50.0)
    s = ctl.initial_state(m0, (0.1, 0.05))
    _, o0 = ctl.step(s, m0, (0.1, 0.05))
    _, o1 = ctl.step(s, m1, (0.1, 0.05))
    dv = np.array(o1.v) - np.array(o0.v)
    np.testing.assert_allclose(dv, art.D[:, 4:] @ [0.02, -0.01], rtol=1e-9, atol=1e-12)
