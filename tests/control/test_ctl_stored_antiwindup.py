"""The shipped artifacts carry their anti-windup gain; the runtime needs no scipy.

Every shipped controller stores ``antiwindup.L``. Golden value, bit for bit: it is what
:func:`trms_hil.control.statespace.antiwindup_gain` (scipy's discrete Riccati solver) gives
for the artifact's own ``A``, ``C`` and weights, i.e. what the runtime computed at load
before L was stored, so loops built from the stored gain run exactly as before. With L
stored, loading an artifact and building the runtime controller imports no scipy (it cost
the service's start-up 170-350 ms here).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trms_hil.control.statespace import antiwindup_gain

CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"
SHIPPED = sorted(p.name for p in CONTROLLERS.glob("*.json"))


def test_every_controller_is_shipped_here():
    assert {"moi.json", "moi_rate.json", "mixsyn.json", "lsc.json", "pid.json"} <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_stored_gain_is_the_riccati_gain_bit_for_bit(name):
    d = json.loads((CONTROLLERS / name).read_text())
    aw = d["antiwindup"]
    assert aw["method"] == "observer" and aw["L"] is not None
    L = np.array(aw["L"], dtype=float)
    expected = antiwindup_gain(np.array(d["A"], dtype=float), np.array(d["C"], dtype=float),
                               aw["q"], aw["r"])  # fmt: skip
    assert L.shape == expected.shape and np.array_equal(L, expected)


def test_the_designers_store_the_gain():
    from trms_hil.control.ndi import ndi_design_model
    from trms_hil.design.lqi import lqi_artifact

    art = lqi_artifact(ndi_design_model(), 0.01)
    assert art.antiwindup.L is not None
    assert np.array_equal(art.antiwindup.L, antiwindup_gain(art.A, art.C))


def test_building_the_runtime_controller_imports_no_scipy():
    code = (
        "import sys\n"
        "from trms_hil.runtime.service import load_service_config\n"
        "from trms_hil.runtime.session import build_controller\n"
        f"build_controller({str(CONTROLLERS / 'moi.json')!r}, load_service_config(None))\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_copy_with_other_matrices_drops_the_stored_gain():
    from trms_hil.control.ndi import ndi_design_model
    from trms_hil.design.lqi import lqi_artifact

    art = lqi_artifact(ndi_design_model(), 0.01)
    assert art.replace(A=art.A * 0.5).antiwindup.L is None  # recomputed at load
    assert art.replace(C=art.C * 0.5).antiwindup.L is None
    assert art.replace(gamma=1.0).antiwindup.L is art.antiwindup.L  # unrelated change


def test_a_file_whose_matrices_were_edited_after_its_gain_is_refused(tmp_path):
    from trms_hil.control.artifact import load_artifact
    from trms_hil.core.errors import ArtifactError

    d = json.loads((CONTROLLERS / "moi.json").read_text())
    assert d["antiwindup"]["L_for"]  # the fingerprint of the A, C, q, r it belongs to
    d["A"][0][0] *= 1.0 + 1e-12  # an edit far too small for any other check to see
    path = tmp_path / "edited.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ArtifactError, match=r"antiwindup\.L': computed for other A, C"):
        load_artifact(path)
    del d["antiwindup"]["L"]  # without the stored gain it is recomputed: accepted
    path.write_text(json.dumps(d))
    assert load_artifact(path).antiwindup.L is None
    d = json.loads((CONTROLLERS / "moi.json").read_text())
    del d["antiwindup"]["L_for"]  # a gain given by hand, without fingerprint: as before
    path.write_text(json.dumps(d))
    assert load_artifact(path).antiwindup.L is not None


def test_a_copy_with_other_weights_drops_the_stored_gain():
    import dataclasses

    from trms_hil.control.ndi import ndi_design_model
    from trms_hil.design.lqi import lqi_artifact

    art = lqi_artifact(ndi_design_model(), 0.01)
    other_q = dataclasses.replace(art.antiwindup, q=2.0)
    assert art.replace(antiwindup=other_q).antiwindup.L is None
    fresh = dataclasses.replace(art.antiwindup, L=np.zeros_like(art.antiwindup.L))
    assert art.replace(A=art.A, antiwindup=fresh).antiwindup.L is fresh.L  # given anew
