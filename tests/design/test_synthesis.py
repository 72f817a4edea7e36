"""H∞ synthesis: own γ iteration cross-checked against python-control's hinfsyn, the
independent verification, error messages, norms and discretization."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from trms_hil.design.discretize import c2d, check_discrete_loop
from trms_hil.design.lti import StateSpace, feedback_lft, freqresp, hinf_norm, sigma
from trms_hil.design.pipeline import design_model
from trms_hil.design.plant import build_generalized_plant
from trms_hil.design.synthesis import (
    SynthesisError,
    gamma_feasible,
    hinf_synthesize,
    verify_controller,
)
from trms_hil.design.weights import (
    ControlWeight,
    DisturbanceModel,
    NoiseWeight,
    PerformanceWeight,
    ReferenceModel,
    WeightSet,
)


def _weights(
    wb: tuple[float, float] = (5.0, 3.0), wu: float = 0.05, kind: str = "input"
) -> WeightSet:
    return WeightSet(
        Wp=(PerformanceWeight(2.0, wb[0], 1e-3), PerformanceWeight(2.0, wb[1], 1e-3)),
        Wu=(ControlWeight(wu, wu * 0.1, 5.0),) * 2,
        Wn=(NoiseWeight(0.01, 1e-5, 10.0),) * 2,
        M=(ReferenceModel(0.3), ReferenceModel(0.4)),
        Gd=DisturbanceModel(kind, (1.0, 1.0), (0.3, 0.3)),
    )


CASES = [
    ("ndi", _weights()),
    ("linear", _weights((3.0, 2.0), 0.2)),
    ("ndi", _weights((2.0, 1.5), 0.1, "both")),
]


@pytest.mark.parametrize(("structure", "ws"), CASES)
def test_gamma_matches_python_control_hinfsyn(structure: str, ws: WeightSet) -> None:
    """Same generalized plant into control.hinfsyn (slycot sb10ad from gamma = 1e100).

    python-control's γ is its own bisection's estimate; our γ (bisection to rtol 1e-3
    on the Glover-Doyle conditions) must agree with the norm of *its* closed loop to
    within the tolerances, and our recomputed closed-loop norm must equal our γ.
    """
    import control as ct

    gp = build_generalized_plant(design_model(structure).G, ws)
    ours = hinf_synthesize(gp.P, 4, 2, gamma_min=0.01, gamma_max=100.0, rtol=1e-4)
    P = gp.P
    _K, CL, _gam, _ = ct.hinfsyn(ct.ss(P.A, P.B, P.C, P.D), 4, 2)
    their_norm = hinf_norm(StateSpace.make(CL.A, CL.B, CL.C, CL.D)).norm
    assert their_norm >= ours.gamma_lower * (1 - 1e-6)  # nobody beats the optimum
    assert abs(ours.gamma - their_norm) <= 2e-3 * their_norm
    assert ours.verification.ok
    assert abs(ours.verification.norm - ours.gamma) <= 1e-3 * ours.gamma


def test_feasibility_is_monotone_and_brackets_gamma() -> None:
    gp = build_generalized_plant(design_model("ndi").G, _weights())
    r = hinf_synthesize(gp.P, 4, 2, rtol=1e-4)
    g = r.gamma
    assert gamma_feasible(gp.P, 4, 2, g * 1.01)
    assert gamma_feasible(gp.P, 4, 2, g * 3)
    assert not gamma_feasible(gp.P, 4, 2, g * 0.99)
    assert not gamma_feasible(gp.P, 4, 2, g * 0.5)
    assert r.gamma_lower < g and g / r.gamma_lower - 1 <= 1e-4 + 1e-12


def test_verification_catches_a_bad_controller() -> None:
    """slycot's sb10fd below γ_opt returns a controller without complaint; ours refuses it."""
    from trms_hil.design.synthesis import _sb10fd

    gp = build_generalized_plant(design_model("ndi").G, _weights())
    r = hinf_synthesize(gp.P, 4, 2)
    K_bad, _ = _sb10fd(gp.P, 4, 2, 0.9 * r.gamma_lower)
    v, _ = verify_controller(gp.P, K_bad, 4, 2, 0.9 * r.gamma_lower)
    assert not v.ok
    v2, _ = verify_controller(gp.P, r.K, 4, 2, r.gamma, r.gamma_lower)
    assert v2.ok and v2.stable


def test_infeasible_gamma_max_message() -> None:
    gp = build_generalized_plant(design_model("ndi").G, _weights((30.0, 30.0), 1.0))
    with pytest.raises(SynthesisError, match=r"gamma <= 0\.5"):
        hinf_synthesize(gp.P, 4, 2, gamma_min=0.1, gamma_max=0.5)


def test_rank_condition_messages() -> None:
    # output disturbance alone leaves the integrators unexcited: P21 loses rank at w = 0
    gp = build_generalized_plant(design_model("ndi").G, _weights(kind="output"))
    with pytest.raises(SynthesisError, match="P21"):
        hinf_synthesize(gp.P, 4, 2)
    # D12 = 0 (no control weight)
    P = gp.P
    D = P.D.copy()
    D[2:4, 6:8] = 0.0
    with pytest.raises(SynthesisError, match="D12"):
        hinf_synthesize(StateSpace(P.A, P.B, P.C, D), 4, 2)
    D = P.D.copy()
    D[6:8, 4:6] = 0.0  # no noise at the measurement
    D[6:8, 2:4] = 0.0
    with pytest.raises(SynthesisError, match="D21"):
        hinf_synthesize(StateSpace(P.A, P.B, P.C, D), 4, 2)


def test_hinf_norm_against_dense_sweep_and_ab13dd() -> None:
    import slycot

    rng = np.random.default_rng(3)
    for _ in range(5):
        n = 6
        A = rng.standard_normal((n, n))
        A -= (np.max(np.linalg.eigvals(A).real) + 0.3) * np.eye(n)
        sys = StateSpace(
            A,
            rng.standard_normal((n, 2)),
            rng.standard_normal((3, n)),
            0.1 * rng.standard_normal((3, 2)),
        )
        h = hinf_norm(sys, rtol=1e-9)
        w = np.logspace(-3, 3, 20000)
        dense = float(np.max(sigma(sys, w)[:, 0]))
        assert dense <= h.norm * (1 + 1e-8)
        assert h.norm - dense <= 1e-3 * h.norm  # the sweep is dense enough to get close
        ref = slycot.ab13dd(
            "C", "I", "N", "D", n, 2, 3, A, np.eye(n), sys.B, sys.C, sys.D, tol=1e-10
        )[0]
        assert abs(h.norm - ref) <= 1e-7 * ref
    unstable = StateSpace.make([[0.5]], [[1.0]], [[1.0]], [[0.0]])
    assert hinf_norm(unstable).norm == float("inf")


def test_feedback_lft_matches_frequency_domain() -> None:
    gp = build_generalized_plant(design_model("ndi").G, _weights())
    r = hinf_synthesize(gp.P, 4, 2)
    cl = feedback_lft(gp.P, r.K, 4, 2)
    for w in (0.1, 2.0, 30.0):
        P = freqresp(gp.P, np.array([w]))[0]
        K = freqresp(r.K, np.array([w]))[0]
        P11, P12, P21, P22 = P[:4, :6], P[:4, 6:], P[4:, :6], P[4:, 6:]
        expect = P11 + P12 @ K @ np.linalg.solve(np.eye(4) - P22 @ K, P21)
        got = freqresp(cl, np.array([w]))[0]
        assert np.allclose(got, expect, rtol=1e-8, atol=1e-10)


def test_c2d_tustin_prewarp_and_zoh() -> None:
    sys = StateSpace.make([[-1.0, 2.0], [-3.0, -0.5]], [[1.0], [0.5]], [[1.0, 0.0]], [[0.1]])
    Ts = 0.01
    w0 = 40.0
    d = c2d(sys, Ts, "tustin", w0)
    # prewarped: exact match at w0
    assert np.allclose(freqresp(d, np.array([w0])), freqresp(sys, np.array([w0])), rtol=1e-10)
    plain = c2d(sys, Ts, "tustin")
    num, den = scipy.signal.ss2tf(sys.A, sys.B, sys.C, sys.D)
    ref = scipy.signal.cont2discrete((num, den), Ts, method="bilinear")
    zw = np.exp(1j * 3.0 * Ts)
    ref_val = np.polyval(ref[0].ravel(), zw) / np.polyval(ref[1], zw)
    assert abs(freqresp(plain, np.array([3.0]))[0, 0, 0] - ref_val) < 1e-9
    z = c2d(sys, Ts, "zoh")
    Ad, Bd, *_ = scipy.signal.cont2discrete((sys.A, sys.B, sys.C, sys.D), Ts, method="zoh")
    assert np.allclose(z.A, Ad) and np.allclose(z.B, Bd)
    with pytest.raises(ValueError, match="Nyquist"):
        c2d(sys, Ts, "tustin", 400.0)


def test_discrete_loop_check() -> None:
    gp = build_generalized_plant(design_model("ndi").G, _weights())
    r = hinf_synthesize(gp.P, 4, 2)
    Kd = c2d(r.K, 0.01)
    Gd = c2d(design_model("ndi").G, 0.01, "zoh")
    chk = check_discrete_loop(Kd, Gd)
    assert chk.stable and chk.loop_radius < 1 and chk.controller_radius < 1
    # the same controller with the feedback sign flipped does not stabilize
    flipped = StateSpace(
        Kd.A,
        np.hstack([Kd.B[:, :2], -Kd.B[:, 2:]]),
        Kd.C,
        np.hstack([Kd.D[:, :2], -Kd.D[:, 2:]]),
        0.01,
    )
    assert not check_discrete_loop(flipped, Gd).stable
