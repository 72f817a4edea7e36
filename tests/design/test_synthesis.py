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


# ---------------------------------------------------------------- the γ search and blocks
def _one_block(P: StateSpace, ny: int, nu: int) -> list:
    """The whole plant as a single sub-problem (no split)."""
    from trms_hil.design import synthesis as S

    idx = (np.arange(P.nstates), np.arange(P.ninputs), np.arange(P.noutputs))
    return [S._Block(*idx, P, ny, nu, S._parts(P, ny, nu))]


@pytest.mark.parametrize(("structure", "ws"), CASES)
def test_gamma_is_the_smallest_feasible_grid_point(structure: str, ws: WeightSet) -> None:
    """γ lies on the grid (1 + rtol)^k, is feasible on the whole (unsplit) plant and the
    grid point below it is not: whatever path the root-finder took."""
    gp = build_generalized_plant(design_model(structure).G, ws)
    rtol = 1e-3
    r = hinf_synthesize(gp.P, 4, 2, gamma_min=0.01, gamma_max=100.0, rtol=rtol)
    k = np.log(r.gamma) / np.log1p(rtol)
    assert abs(k - round(k)) < 1e-6
    assert gamma_feasible(gp.P, 4, 2, r.gamma)
    assert not gamma_feasible(gp.P, 4, 2, r.gamma / (1 + rtol) * (1 + 1e-12))
    assert r.gamma_lower == pytest.approx(r.gamma / (1 + rtol), rel=1e-12)
    # a different bracket (another search path) lands on the same grid point
    r2 = hinf_synthesize(gp.P, 4, 2, gamma_min=0.2, gamma_max=7.0, rtol=rtol)
    assert r2.gamma == r.gamma


def test_split_into_axes_equals_the_whole_problem(monkeypatch: pytest.MonkeyPatch) -> None:
    """The NDI design plant splits into one problem per axis; γ and the controller's
    frequency response equal those of the unsplit problem (and of slycot sb10fd at that
    γ on the whole plant)."""
    from trms_hil.design import synthesis as S

    gp = build_generalized_plant(design_model("ndi").G, _weights())
    blocks = S._blocks(gp.P, 4, 2)
    assert len(blocks) == 2
    assert sorted(int(b.P.nstates) for b in blocks) == [8, 8]
    split = hinf_synthesize(gp.P, 4, 2)
    with monkeypatch.context() as m:
        m.setattr(S, "_blocks", _one_block)
        whole = hinf_synthesize(gp.P, 4, 2)
    assert whole.gamma == split.gamma and whole.gamma_lower == split.gamma_lower
    K_sb, _ = S._sb10fd(gp.P, 4, 2, split.gamma)
    w = np.logspace(-2, 4, 60)
    ref = freqresp(K_sb, w)
    for K in (split.K, whole.K):
        err = np.max(np.abs(freqresp(K, w) - ref)) / np.max(np.abs(ref))
        assert err < 1e-7
    # the split controller is block diagonal: u1 sees only [r1, y1], u2 only [r2, y2]
    Kw = freqresp(split.K, np.array([1.0, 30.0]))
    assert np.all(Kw[:, 0, [1, 3]] == 0) and np.all(Kw[:, 1, [0, 2]] == 0)


def test_central_controller_formula_against_sb10fd() -> None:
    """Our central controller (from the X, Y of the feasibility test) has slycot sb10fd's
    transfer function at the same γ, on coupled (linear) and split plants, at γ_opt and
    above; with D11 != 0 (an output disturbance) the formula declines and sb10fd is used."""
    from trms_hil.design import synthesis as S

    w = np.logspace(-2, 4, 40)
    for structure, ws in CASES:
        gp = build_generalized_plant(design_model(structure).G, ws)
        r = hinf_synthesize(gp.P, 4, 2)
        for g in (r.gamma, 1.3 * r.gamma):
            for b in S._blocks(gp.P, 4, 2):
                f, X, Y = S._solve(b.parts, g)
                assert f is not None and f < 0
                res = S._central(b.P, b.ny, b.nu, g, b.parts, X, Y)
                nz, nw = b.P.noutputs - b.ny, b.P.ninputs - b.nu
                if np.any(b.P.D[:nz, :nw]):
                    assert res is None
                    continue
                assert res is not None
                ref = freqresp(S._sb10fd(b.P, b.ny, b.nu, g)[0], w)
                err = np.max(np.abs(freqresp(res[0], w) - ref)) / np.max(np.abs(ref))
                assert err < 1e-6, (structure, g, err)


def test_components_of_a_permuted_block_diagonal_system() -> None:
    from trms_hil.design.synthesis import components

    rng = np.random.default_rng(5)
    parts = [StateSpace(rng.standard_normal((n, n)), rng.standard_normal((n, m)),
                        rng.standard_normal((p, n)), rng.standard_normal((p, m)))
             for n, m, p in ((3, 2, 1), (2, 1, 2), (4, 1, 1))]  # fmt: skip
    from trms_hil.design.weights import diag_ss

    D = diag_ss(parts)
    px, pu, py = rng.permutation(9), rng.permutation(4), rng.permutation(4)
    sys = StateSpace(D.A[np.ix_(px, px)], D.B[np.ix_(px, pu)], D.C[np.ix_(py, px)],
                     D.D[np.ix_(py, pu)])  # fmt: skip
    comps = components(sys)
    assert len(comps) == 3
    sizes = sorted((len(x), len(u), len(y)) for x, u, y in comps)
    assert sizes == [(2, 1, 2), (3, 2, 1), (4, 1, 1)]
    # every nonzero entry stays inside one component
    lab_x, lab_u, lab_y = np.empty(9, int), np.empty(4, int), np.empty(4, int)
    for c, (x, u, y) in enumerate(comps):
        lab_x[x], lab_u[u], lab_y[y] = c, c, c
    i, j = np.nonzero(sys.A)
    assert np.all(lab_x[i] == lab_x[j])
    i, j = np.nonzero(sys.B)
    assert np.all(lab_x[i] == lab_u[j])
    coupled = StateSpace(sys.A + 1e-3, sys.B, sys.C, sys.D)
    assert len(components(coupled)) == 1


def test_reduced_riccati_equals_the_full_one() -> None:
    """The states dropped from the X (Y) Riccati equation are exact zero rows of the full
    equation's stabilizing solution, and the kept block equals the reduced solution."""
    from trms_hil.design import synthesis as S

    gp = build_generalized_plant(design_model("ndi").G, _weights())
    for b in S._blocks(gp.P, 4, 2):
        p = b.parts
        assert p.kx.size < b.P.nstates and p.ky.size < b.P.nstates
        g = 2.0
        f, X, Y = S._solve(p, g)
        # the full Hamiltonians, no reduction
        P = b.P
        nw, nz = P.ninputs - b.nu, P.noutputs - b.ny
        A, B, C, D = P.A, P.B, P.C, P.D
        n = A.shape[0]
        B1, C1, D1d, Dd1 = B[:, :nw], C[:nz], D[:nz, :], D[:, :nw]
        R = D1d.T @ D1d
        R[:nw, :nw] -= g * g * np.eye(nw)
        H = np.block([[A, np.zeros((n, n))], [-C1.T @ C1, -A.T]]) - np.vstack(
            [B, -C1.T @ D1d]) @ np.linalg.solve(R, np.hstack([D1d.T @ C1, B.T]))  # fmt: skip
        Xf = S._ric(H)
        Rt = Dd1 @ Dd1.T
        Rt[:nz, :nz] -= g * g * np.eye(nz)
        J = np.block([[A.T, np.zeros((n, n))], [-B1 @ B1.T, -A]]) - np.vstack(
            [C.T, -B1 @ Dd1.T]) @ np.linalg.solve(Rt, np.hstack([Dd1 @ B1.T, C]))  # fmt: skip
        Yf = S._ric(J)
        assert Xf is not None and Yf is not None
        scale = max(1.0, np.max(np.abs(Xf)))
        assert np.max(np.abs(Xf[np.ix_(p.kx, p.kx)] - X)) <= 1e-9 * scale
        drop = np.setdiff1d(np.arange(n), p.kx)
        assert np.all(np.abs(Xf[drop]) <= 1e-12 * scale)
        scale = max(1.0, np.max(np.abs(Yf)))
        assert np.max(np.abs(Yf[np.ix_(p.ky, p.ky)] - Y)) <= 1e-9 * scale
        drop = np.setdiff1d(np.arange(n), p.ky)
        assert np.all(np.abs(Yf[drop]) <= 1e-12 * scale)
        rho = np.max(np.abs(np.linalg.eigvals(Xf @ Yf)))
        assert f == pytest.approx(np.log(rho / g**2), rel=1e-9, abs=1e-12)


def test_max_norm_bounds_only_the_blocks_below_the_largest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The verification's norm is the largest full-accuracy ab13dd norm of the closed
    loop's blocks; a block whose coarse ab13dd bound is below it is not recomputed, and
    a wrong guess of which block is largest changes the cost only, not the value."""
    from trms_hil.design import synthesis as S

    gp = build_generalized_plant(design_model("ndi").G, _weights((5.0, 1.0)))
    r = hinf_synthesize(gp.P, 4, 2)
    subs = [S._sub(r.closed_loop, *c) for c in S.components(r.closed_loop)]
    assert len(subs) == 2
    full = [S._ab13dd(s) for s in subs]  # (norm, peak) to 1e-6 on every block
    big = max(range(2), key=lambda i: full[i][0])
    assert full[1 - big][0] < 0.9 * full[big][0]  # the axes are far apart
    exact: list[StateSpace] = []
    norm_of = S._norm_of
    monkeypatch.setattr(S, "_norm_of", lambda s: exact.append(s) or norm_of(s))
    assert S._max_norm(subs) == full[big]
    assert [id(s) for s in exact] == [id(subs[big])]  # the other one: only the coarse bound
    assert r.verification.norm == full[big][0] and r.verification.peak_w_rad_s == full[big][1]
    exact.clear()
    dc_gain = S._dc_gain
    monkeypatch.setattr(S, "_dc_gain", lambda s: -dc_gain(s))  # the wrong block first
    assert S._max_norm(subs) == full[big]
    assert len(exact) == 2


@pytest.mark.parametrize(("wb", "searches"), [((1.0, 3.0), 1), ((1.0, 5.0), 2)])
def test_other_axis_checked_at_the_final_gamma_by_the_verification(
    monkeypatch: pytest.MonkeyPatch, wb: tuple[float, float], searches: int
) -> None:
    """With D11 != 0 (sb10fd's controllers) the axis that did not lead the search gets no
    Riccati test at the final γ when the verification bounds its closed loop below γ (a
    controller achieving less than γ exists); when it cannot (wb (1, 5): the midpoint
    picks the wrong axis to lead, whose γ is infeasible for the other one) the test runs
    and so does the search again. Either way γ and K are those of the search that tests
    every block (verify=False defers nothing)."""
    from trms_hil.design import synthesis as S

    gp = build_generalized_plant(design_model("ndi").G, _weights(wb, 0.05, "both"))
    ref = hinf_synthesize(gp.P, 4, 2, verify=False)
    calls: list[object] = []
    search = S._gamma_search
    monkeypatch.setattr(S, "_gamma_search", lambda *a: calls.append(a) or search(*a))
    tests: list[tuple[int, float]] = []
    solve = S._solve
    monkeypatch.setattr(S, "_solve", lambda p, g: tests.append((id(p), g)) or solve(p, g))
    r = hinf_synthesize(gp.P, 4, 2)
    assert len(calls) == searches
    if searches == 1:  # at the final γ only the lead was tested
        assert len({p for p, g in tests if g == r.gamma}) == 1
    assert (r.gamma, r.gamma_lower, r.iterations) == (ref.gamma, ref.gamma_lower, ref.iterations)
    for k in "ABCD":
        assert np.array_equal(getattr(r.K, k), getattr(ref.K, k))
    assert r.verification.ok


def test_sb10fd_failing_on_the_deferred_axis_falls_back_to_its_test(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """sb10fd raising for the axis whose test was deferred (its Riccati equation has no
    solution at the leading axis's γ) is not an error by itself: that axis is tested,
    and the controller formed again (here the test passes, so the second sb10fd call,
    which succeeds, gives the same controller as the search that tests every block)."""
    from trms_hil.design import synthesis as S

    gp = build_generalized_plant(design_model("ndi").G, _weights((1.0, 3.0), 0.05, "both"))
    ref = hinf_synthesize(gp.P, 4, 2, verify=False)
    sb10fd = S._sb10fd
    raised: list[float] = []

    def once(P: StateSpace, ny: int, nu: int, gamma: float) -> object:
        if len(raised) == 0 and P.nstates < gp.P.nstates:
            raised.append(gamma)
            raise SynthesisError("sb10fd: the Y-Riccati equation has no stabilizing solution")
        return sb10fd(P, ny, nu, gamma)

    monkeypatch.setattr(S, "_sb10fd", once)
    r = hinf_synthesize(gp.P, 4, 2)
    assert raised == [ref.gamma]
    assert (r.gamma, r.gamma_lower) == (ref.gamma, ref.gamma_lower)
    for k in "ABCD":
        assert np.array_equal(getattr(r.K, k), getattr(ref.K, k))
