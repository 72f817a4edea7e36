"""Phase-2 design options (trms_hil.design.pipeline): the exact discrete (w-plane) design
with the loop delay in the design model, the explicit 2-DOF structure (feedback from the
regulation problem, reference path = Bessel reference model + exact model inverse), and
the new weight shapes; each checked by an independent computation (python-control's
c2d, frequency responses of the composed systems, a frequency sweep of the discrete
closed loop, scipy's Bessel filter).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal as sig

import control as ct
from trms_hil.core.errors import ConfigError
from trms_hil.design.lti import StateSpace, freqresp
from trms_hil.design.pipeline import (
    DesignOptions,
    design_hinf,
    design_model,
    feedforward_generator,
    sampled_design_model,
    to_wplane,
)
from trms_hil.design.plant import build_feedback_plant
from trms_hil.design.weights import (
    ControlWeight,
    NoiseWeight,
    PerformanceWeight,
    ReferenceModel,
    WeightSet,
)

Ts = 0.01
BESSEL = (ReferenceModel(0.80, 5, shape="bessel"), ReferenceModel(0.90, 5, shape="bessel"))
WS = WeightSet(
    Wp=(PerformanceWeight(2.0, 1.5, 1e-3), PerformanceWeight(2.0, 1.5, 1e-3)),
    Wu=(ControlWeight(1.0, 0.02, 20.0, order=2), ControlWeight(1.0, 0.02, 20.0, order=2)),
    Wn=(NoiseWeight(0.01, 1e-5, 10.0), NoiseWeight(0.01, 1e-5, 10.0)),
    M=BESSEL,
)


def _resp(sys: StateSpace, w: np.ndarray) -> np.ndarray:
    return freqresp(sys, w)


def test_wplane_is_the_inverse_tustin_map_and_keeps_the_frequency_response() -> None:
    """The delayed ZOH plant: python-control's c2d times z^-1 (one period); its w-plane
    image at w = j(2/Ts)tan(ωTs/2) equals it on the unit circle, and Tustin maps it back."""
    G = design_model("ndi").G
    Gz = sampled_design_model(G, Ts, 0.01)
    ref = ct.c2d(ct.ss(G.A, G.B, G.C, G.D), Ts, "zoh")
    w = np.logspace(-2, math.log10(0.99 * math.pi / Ts), 60)
    z = np.exp(1j * w * Ts)
    mine = _resp(Gz, w)
    theirs = np.moveaxis(ref(z), -1, 0) / z[:, None, None]
    np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-12)
    Gw = to_wplane(Gz)
    nu = 2 / Ts * np.tan(w * Ts / 2)
    np.testing.assert_allclose(_resp(Gw, nu), mine, rtol=1e-8, atol=1e-12)
    from trms_hil.design.discretize import c2d

    back = c2d(Gw, Ts, "tustin")
    np.testing.assert_allclose(_resp(back, w), mine, rtol=1e-8, atol=1e-12)


BINOMIAL_YAW = (BESSEL[0], ReferenceModel(0.17, 5, shape="binomial"))


@pytest.mark.parametrize("models", [BESSEL, BINOMIAL_YAW], ids=["bessel", "binomial_yaw"])
@pytest.mark.parametrize("structure", ["ndi", "linear"])
def test_feedforward_generator_is_an_exact_model_inverse(
    structure: str, models: tuple[ReferenceModel, ReferenceModel]
) -> None:
    """G(s)·F_u(s) = F_y(s) = M(s) at every frequency: the feedforward drives the
    (coupled, for linear) design model exactly along the reference model (Bessel on both
    axes, or the shipped pair: Bessel pitch, binomial yaw)."""
    G = design_model(structure).G
    F = feedforward_generator(G, models)
    w = np.logspace(-2, 2, 40)
    Fy = _resp(StateSpace(F.A, F.B, F.C[:2], F.D[:2]), w)
    Fu = _resp(StateSpace(F.A, F.B, F.C[2:], F.D[2:]), w)
    Gf = _resp(G, w)
    np.testing.assert_allclose(np.einsum("wij,wjk->wik", Gf, Fu), Fy, rtol=1e-8, atol=1e-10)
    for i, m in enumerate(models):
        np.testing.assert_allclose(Fy[:, i, i], _resp(m.to_ss(), w)[:, 0, 0], rtol=1e-8, atol=1e-12)
        assert np.max(np.abs(Fy[:, i, 1 - i])) < 1e-12
    with pytest.raises(ConfigError, match="bessel"):
        feedforward_generator(G, (ReferenceModel(0.3, 2), BESSEL[1]))
    with pytest.raises(ConfigError, match="order >= 3"):
        feedforward_generator(G, (ReferenceModel(0.1, 2, shape="binomial"), BESSEL[1]))


def test_binomial_reference_model_is_the_erlang_step_without_overshoot() -> None:
    """``shape = "binomial"``: M(s) = 1/(T s + 1)^n (its frequency response against the
    formula), whose step is the Erlang distribution function 1 - e^(-t/T) Σ_{k<n}
    (t/T)^k/k! (closed form against scipy's simulation of the chain): monotone, no
    overshoot, 2 % settling at 10.5 T for n = 5 (the root of the closed form)."""
    from scipy.optimize import brentq

    T, n = 0.17, 5
    m = ReferenceModel(T, n, shape="binomial")
    w = np.logspace(-2, 2, 30)
    np.testing.assert_allclose(_resp(m.to_ss(), w)[:, 0, 0], 1.0 / (1j * w * T + 1.0) ** n,
                               rtol=1e-9, atol=1e-14)  # fmt: skip
    t = np.linspace(0.0, 4.0, 2001)
    ss = m.to_ss()
    _, y = sig.step(sig.StateSpace(ss.A, ss.B, ss.C, ss.D), T=t)

    def erlang(tt: np.ndarray | float) -> np.ndarray:
        x = np.asarray(tt) / T
        return 1.0 - np.exp(-x) * sum(x**k / math.factorial(k) for k in range(n))

    np.testing.assert_allclose(y, erlang(t), atol=1e-9)
    assert np.all(np.diff(y) >= -1e-12) and y.max() <= 1.0
    ts = brentq(lambda tt: float(erlang(tt)) - 0.98, T, 30 * T)
    assert ts / T == pytest.approx(10.5, abs=0.1)
    last_out = t[np.flatnonzero(np.abs(y - 1.0) > 0.02)[-1]]
    assert abs(last_out - ts) <= t[1]


def test_feedforward_design_tracks_the_reference_model_on_the_design_plant() -> None:
    """Nominal linear loop (controller + ZOH design plant): the step follows M to within
    0.3 % of the step (the half-period read-ahead of the held feedforward)."""
    from trms_hil.design.evaluate import STEP_RAD  # noqa: F401
    from trms_hil.linsys import step_response

    opts = DesignOptions(discretization="wplane", design_delay_s=0.01, two_dof="feedforward",
                         gamma_min=0.01, gamma_max=100.0)  # fmt: skip
    d = design_hinf(WS, opts)
    from trms_hil.linsys import discrete_loop

    cl = discrete_loop(d.Kd, d.Gd)
    n = 400
    for ax in (0, 1):
        y = step_response(cl, n, ax, 1.0)[:, :2]
        m = BESSEL[ax].to_ss()
        md = ct.c2d(ct.ss(m.A, m.B, m.C, m.D), Ts, "zoh")
        ym = ct.forced_response(md, np.arange(n) * Ts, np.ones(n)).outputs
        assert np.max(np.abs(y[:, ax] - ym)) < 3e-3


def test_wplane_design_gamma_holds_in_discrete_time() -> None:
    """The discrete closed loop (Tustin image of the w-plane generalized plant with the
    designed discrete K): a frequency sweep of its largest singular value stays at or
    below γ and reaches it (the bilinear map preserves the H∞ norm)."""
    from trms_hil.design.discretize import c2d
    from trms_hil.linsys import feedback_lft

    opts = DesignOptions(discretization="wplane", design_delay_s=0.01, two_dof="feedforward",
                         gamma_min=0.01, gamma_max=100.0)  # fmt: skip
    d = design_hinf(WS, opts)
    Gw = to_wplane(sampled_design_model(design_model("ndi").G, Ts, 0.01))
    Pz = c2d(build_feedback_plant(Gw, WS).P, Ts, "tustin")
    Kz = c2d(d.synthesis.K, Ts, "tustin")
    cl = feedback_lft(Pz, Kz, 2, 2)
    w = np.logspace(-3, math.log10(math.pi / Ts * 0.99999), 4000)
    peak = float(np.max(np.linalg.svd(_resp(cl, w), compute_uv=False)[:, 0]))
    assert peak <= d.gamma * (1 + 1e-6)
    assert peak >= d.gamma * 0.9


def test_new_weight_shapes() -> None:
    """Bessel reference model: scipy's bessel(norm='delay') scaled by T, unit DC gain and
    group delay T at DC; second-order Wu: lf at DC, hf at high frequency, slope +2."""
    for n in (3, 4, 5, 6):
        m = ReferenceModel(0.7, n, shape="bessel")
        b, a = sig.bessel(n, 1 / 0.7, analog=True, norm="delay")
        w = np.logspace(-2, 2, 30)
        _, h = sig.freqs(b, a, w)
        np.testing.assert_allclose(_resp(m.to_ss(), w)[:, 0, 0], h, rtol=1e-7, atol=1e-12)
        dw = 1e-4
        ph = np.unwrap(np.angle(_resp(m.to_ss(), np.array([dw, 2 * dw]))[:, 0, 0]))
        assert -(ph[1] - ph[0]) / dw == pytest.approx(0.7, rel=1e-3)
    wu = ControlWeight(hf=2.0, lf=0.01, wc_rad_s=30.0, order=2).to_ss()
    w = np.logspace(-3, 5, 50)
    w1 = 30.0 * math.sqrt(0.01 / 2.0)
    s = 1j * w
    np.testing.assert_allclose(_resp(wu, w)[:, 0, 0], 0.01 * ((s / w1 + 1) / (s / 30.0 + 1)) ** 2,
                               rtol=1e-9)  # fmt: skip
    with pytest.raises(ConfigError, match="order"):
        ReferenceModel(0.5, 7, shape="bessel")
    with pytest.raises(ConfigError, match="shape"):
        ReferenceModel(0.5, 3, shape="chebyshev")
    with pytest.raises(ConfigError, match="design_delay_s"):
        DesignOptions(design_delay_s=0.01)  # needs wplane
    with pytest.raises(ConfigError, match="two_dof"):
        DesignOptions(two_dof="both")
