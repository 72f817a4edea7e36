"""Weights and the generalized plant of Eqs. 30-34.

The generalized plant is checked block by block against its definition, evaluated from
the weights' and the plant's own frequency responses (no python-control).
"""

from __future__ import annotations

import numpy as np
import pytest

from trms_hil.core.errors import ConfigError
from trms_hil.design.lti import StateSpace, freqresp
from trms_hil.design.pipeline import design_model
from trms_hil.design.plant import build_generalized_plant
from trms_hil.design.weights import (
    ControlWeight,
    DisturbanceModel,
    NoiseWeight,
    PerformanceWeight,
    ReferenceModel,
    WeightSet,
)


def _tf(sys: StateSpace, w: float) -> np.ndarray:
    return freqresp(sys, np.array([w]))[0]


@pytest.mark.parametrize("order", [1, 2, 3])
def test_performance_weight_gains(order: int) -> None:
    w = PerformanceWeight(Ms=2.0, wb_rad_s=3.0, A=1e-3, order=order)
    ss = w.to_ss()
    assert ss.nstates == order
    # DC gain 1/A, high-frequency gain 1/Ms, |Wp(j wb)| of one section = |(j/ms + 1)/(j + a)| wb/wb
    assert abs(ss.dcgain()[0, 0] - 1e3) < 1e-6 * 1e3
    assert abs(abs(_tf(ss, 1e7)[0, 0]) - 0.5) < 1e-3
    ms, a = 2.0 ** (1 / order), 1e-3 ** (1 / order)
    expect = abs((1j * 3.0 / ms + 3.0) / (1j * 3.0 + 3.0 * a)) ** order
    assert abs(abs(_tf(ss, 3.0)[0, 0]) - expect) < 1e-9 * expect


def test_control_and_noise_weights_are_high_pass() -> None:
    wu = ControlWeight(hf=0.5, lf=0.05, wc_rad_s=4.0).to_ss()
    assert abs(wu.dcgain()[0, 0] - 0.05) < 1e-12
    assert abs(abs(_tf(wu, 1e8)[0, 0]) - 0.5) < 1e-6
    assert ControlWeight(hf=0.3, lf=0.3).to_ss().nstates == 0
    wn = NoiseWeight(hf=0.01, lf=1e-5, wc_rad_s=10.0).to_ss()
    assert abs(wn.dcgain()[0, 0] - 1e-5) < 1e-15
    assert abs(abs(_tf(wn, 1e8)[0, 0]) - 0.01) < 1e-8


def test_reference_model_unit_dc_and_damping() -> None:
    m2 = ReferenceModel(T_s=0.5, order=2, zeta=1.0).to_ss()
    assert abs(m2.dcgain()[0, 0] - 1.0) < 1e-12
    # critically damped: double pole at -1/T
    assert np.allclose(np.sort(m2.poles().real), [-2.0, -2.0], atol=1e-6)
    m1 = ReferenceModel(T_s=0.25, order=1).to_ss()
    assert np.allclose(m1.poles(), [-4.0])


@pytest.mark.parametrize(
    ("cls", "kw", "field"),
    [
        (PerformanceWeight, {"A": 0.0}, "A"),
        (PerformanceWeight, {"Ms": float("nan")}, "Ms"),
        (PerformanceWeight, {"order": 0}, "order"),
        (ControlWeight, {"hf": 0.0}, "hf"),
        (NoiseWeight, {"hf": -1.0}, "hf"),
        (ReferenceModel, {"order": 3}, "order"),
        (DisturbanceModel, {"kind": "sideways"}, "Gd.kind"),
    ],
)
def test_weight_validation_names_the_field(cls: type, kw: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        cls(**kw)


def test_weightset_roundtrip_and_errors() -> None:
    ws = WeightSet(Gd=DisturbanceModel("both", (2.0, 3.0), (0.5, 0.25)))
    again = WeightSet.from_dict(ws.as_dict())
    assert again == ws
    with pytest.raises(ConfigError, match="weights"):
        WeightSet.from_dict({"Wp": [{"Ms": 2.0, "bogus": 1.0}, {}]})


@pytest.mark.parametrize("kind", ["input", "output", "both"])
@pytest.mark.parametrize("structure", ["ndi", "linear"])
def test_generalized_plant_blocks_match_definition(kind: str, structure: str) -> None:
    """P(jw) == [[-Wp M, Wp Gd_y, 0, Wp G], [0, 0, 0, Wu], [I, 0, 0, 0], [0, Gd_y, Wn, G]]."""
    G = design_model(structure).G
    ws = WeightSet(
        Wp=(PerformanceWeight(2.0, 4.0, 1e-3, 2), PerformanceWeight(1.5, 2.0, 1e-2)),
        Wu=(ControlWeight(0.2, 0.02, 5.0), ControlWeight(0.1)),
        Wn=(NoiseWeight(0.01, 1e-5, 10.0), NoiseWeight(0.02, 1e-4, 20.0)),
        M=(ReferenceModel(0.3, 2), ReferenceModel(0.5, 1)),
        Gd=DisturbanceModel(kind, (2.0, 0.5), (0.3, 0.7)),
    )
    gp = build_generalized_plant(G, ws)
    assert (gp.nw, gp.nu, gp.nz, gp.ny) == (6, 2, 4, 4)
    W = ws.ss()
    gi, go = ws.gd_matrices()
    for w in (0.03, 0.7, 5.0, 80.0):
        P = _tf(gp.P, w)
        Gw, Wp, Wu, Wn, M = (_tf(x, w) for x in (G, W["Wp"], W["Wu"], W["Wn"], W["M"]))
        Gd = Gw @ gi + go
        Z = np.zeros((2, 2))
        I = np.eye(2)
        expect = np.block(
            [
                [-Wp @ M, Wp @ Gd, Z, Wp @ Gw],
                [Z, Z, Z, Wu],
                [I, Z, Z, Z],
                [Z, Gd, Wn, Gw],
            ]
        )
        assert np.max(np.abs(P - expect)) <= 1e-10 * max(1.0, np.max(np.abs(expect))), w


def test_ndi_design_model_is_decoupled() -> None:
    G = design_model("ndi").G
    for w in (0.1, 1.0, 10.0):
        g = _tf(G, w)
        assert abs(g[0, 1]) < 1e-14 and abs(g[1, 0]) < 1e-14
    Glin = design_model("linear").G
    assert abs(_tf(Glin, 1.0)[1, 0]) > 1e-3  # the reaction torque couples u1 into yaw
