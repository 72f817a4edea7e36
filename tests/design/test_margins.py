"""Robustness metrics of the runtime loop (trms_hil.design.margins), each checked against
an independent computation: python-control (disk_margins with slycot ab13md,
stability_margins on a dense frequency response), brute-force μ, a fine-step
simulation of the sampled plant, the runtime Controller with the nonlinear plant and a
delay injected, and a long noisy simulation.

Fixture ``data/moi_issue10.json`` is the shipped ``trms_hil/controllers/moi.json`` as of
commit 569a1a7, the controller issue 10 measured (α = 0.25, GM 4.4/3.1 dB, PM
14.7/15.4°, Ms 4.2, delay margin 44 ms, 0.1° noise -> u1 1.04 V rms, u2 0.51 V rms,
about 3 % of the box corners unstable).
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import control as ct
from sim.model import Plant, TRMSParams, linearize
from sim.sensors import Measurement
from trms_hil.control.artifact import load_artifact
from trms_hil.control.controller import Controller
from trms_hil.design import margins as M

FIXTURE = Path(__file__).parent / "data" / "moi_issue10.json"


@pytest.fixture(scope="module")
def art():  # type: ignore[no-untyped-def]
    return load_artifact(FIXTURE)


@pytest.fixture(scope="module")
def rob(art):  # type: ignore[no-untyped-def]
    return M.robustness(art)


# ------------------------------------------------------------------ independent loop
def _ndi_gains(p: TRMSParams) -> tuple[np.ndarray, np.ndarray]:
    """The NDI at the origin by hand (control/ndi.py's equations, linearized on paper):
    u1 = v1 + T10·Mg/(b1·k1)·θ + T11·Mg/(b1·k1)·θ̇ and
    u2 = v2 + c·(T21·k1/T11)·u1 + c·(T20 − T21·T10/T11)·τ1, c = kc·(T0/Tp)·b1/(b2·k2).
    Returns Nv (2x2) and Nx (2x6, on the plant state)."""
    c = p.kc * p.T0 / p.Tp * p.b1 / (p.b2 * p.k2)
    r = c * p.T21 * p.k1 / p.T11
    Nv = np.array([[1.0, 0.0], [r, 1.0]])
    Nx = np.zeros((2, 6))
    Nx[0, 0] = p.T10 * p.Mg / (p.b1 * p.k1)
    Nx[0, 1] = p.T11 * p.Mg / (p.b1 * p.k1)
    Nx[1] = r * Nx[0]
    Nx[1, 4] = c * (p.T20 - p.T21 * p.T10 / p.T11)
    return Nv, Nx


def _ct_loops(art, params=None):  # type: ignore[no-untyped-def]
    """Input and output loop transfers built with python-control only (c2d ZOH of
    sim.model.linearize, the hand-linearized NDI, the artifact's Ky)."""
    p = TRMSParams()
    pl = params if params is not None else p
    Ts = art.Ts
    lin = linearize(pl)
    P = ct.c2d(ct.ss(lin.A, lin.B, np.eye(6), np.zeros((6, 2))), Ts, "zoh")
    Nv, Nx = _ndi_gains(p)
    Ky = ct.ss(art.A, art.B[:, 2:], art.C, art.D[:, 2:], Ts)
    Cy = np.zeros((2, 6))
    Cy[0, 0] = Cy[1, 2] = 1.0

    def g(Dm: np.ndarray) -> ct.StateSpace:
        return ct.ss([], [], [], Dm, Ts)

    Kfb = g(Nv) * Ky * g(Cy) + g(Nx)  # x -> u (positive feedback)
    L_in = -Kfb * P
    # output break: the NDI's rate/rotor feedback stays inside the plant
    Nz = Nx.copy()
    Nz[:, 0] = 0.0
    Pin = ct.feedback(P, g(Nz), sign=+1)  # u_ext -> x with u = u_ext + Nz x
    Kyy = g(Nv) * Ky + g(Nx[:, [0]] @ np.array([[1.0, 0.0]]))
    L_out = -(g(Cy) * Pin * Kyy)
    return L_in, L_out


def _siso(L: ct.StateSpace, i: int) -> ct.StateSpace:
    """Loop seen by channel i with the other loop closed: L_ii − L_ij (1 + L_jj)^-1 L_ji."""
    j = 1 - i
    one = ct.ss([], [], [], [[1.0]], L.dt)
    return L[i, i] - L[i, j] * ct.feedback(one, L[j, j]) * L[j, i]


def _grid(Ts: float) -> np.ndarray:
    return np.logspace(-2, math.log10(math.pi / Ts * 0.99999), 4000)


# ------------------------------------------------------------------ the issue's numbers
def test_shipped_controller_matches_issue_10(rob) -> None:  # type: ignore[no-untyped-def]
    """The measurements quoted by issue 10 (made independently of this module)."""
    assert rob.stable
    sim_in = rob.simultaneous_at("input")
    assert sim_in.alpha == pytest.approx(0.25, abs=0.01)
    u2 = rob.channel("input", "u2")
    assert u2.gain_margin_db == pytest.approx(3.1, abs=0.05)
    assert u2.phase_margin_deg == pytest.approx(15.4, abs=0.05)
    pitch = rob.channel("output", "pitch")
    assert pitch.gain_margin_db == pytest.approx(4.4, abs=0.1)
    assert pitch.phase_margin_deg == pytest.approx(14.7, abs=0.2)
    assert rob.ms_output == pytest.approx(4.2, abs=0.05)
    assert rob.common_delay_margin_s == pytest.approx(0.044, abs=0.0005)
    assert rob.noise is not None
    assert rob.noise.u_rms_v[0] == pytest.approx(1.04, abs=0.01)
    assert rob.noise.u_rms_v[1] == pytest.approx(0.51, abs=0.01)


def test_ndi_linearization_matches_the_hand_derivation() -> None:
    """The central differences of NDI.voltages equal the paper-and-pencil Jacobian."""
    nd = M.ndi_linearization("ndi")
    Nv, Nx = _ndi_gains(TRMSParams())
    np.testing.assert_allclose(nd.Nv, Nv, atol=1e-8)
    # Nm acts on [θ, θ̇, φ̇, τ1, τ2] = plant state without φ
    np.testing.assert_allclose(nd.Nm, Nx[:, [0, 1, 3, 4, 5]], atol=1e-8)
    lin = M.ndi_linearization("linear")
    np.testing.assert_array_equal(lin.Nv, np.eye(2))
    assert not lin.Nm.any()


# ------------------------------------------------------------------ python-control
def test_disk_margins_agree_with_python_control(art, rob) -> None:  # type: ignore[no-untyped-def]
    """Simultaneous: python-control's disk_margins of the MIMO loop (slycot ab13md μ upper
    bound); loop-at-a-time: disk_margins of the SISO loops with the other closed."""
    L_in, L_out = _ct_loops(art)
    w = _grid(art.Ts)
    for point, L in (("input", L_in), ("output", L_out)):
        alpha, _, _ = ct.disk_margins(L, w)
        mine = rob.simultaneous_at(point).alpha
        # the grid can only miss the peak: python-control's α is >= the refined one
        assert mine == pytest.approx(alpha, rel=2e-4)
        assert mine <= alpha * (1 + 1e-9)
        for i, name in enumerate(M._CHANNELS[point]):
            a_i, _, _ = ct.disk_margins(_siso(L, i), w)
            assert rob.channel(point, name).disk_alpha == pytest.approx(a_i, rel=2e-4)


def test_gain_phase_margins_agree_with_python_control(art, rob) -> None:  # type: ignore[no-untyped-def]
    L_in, L_out = _ct_loops(art)
    w = np.logspace(-2, math.log10(math.pi / art.Ts * 0.9999), 6000)
    for point, L in (("input", L_in), ("output", L_out)):
        for i, name in enumerate(M._CHANNELS[point]):
            gm, pm, _, _, wgc, _ = ct.stability_margins(ct.frd(_siso(L, i), w), method="frd")
            c = rob.channel(point, name)
            assert c.gain_margin_db == pytest.approx(20 * math.log10(gm), abs=1e-3)
            assert c.phase_margin_deg == pytest.approx(pm, abs=1e-3)
            assert c.crossover_w_rad_s == pytest.approx(wgc, rel=1e-4)


def test_sensitivity_peaks_against_hinf_norm(art, rob) -> None:  # type: ignore[no-untyped-def]
    """Ms, Mt: the H∞ norm of the discrete S (T = I − S) by the Bruinsma-Steinbuch
    iteration on its bilinear (norm-preserving) continuous equivalent."""
    from trms_hil.design.lti import StateSpace, hinf_norm

    loop = M.runtime_loop(art)

    def dnorm(S: StateSpace) -> float:
        # z = (1 + s)/(1 - s) maps the unit circle onto the imaginary axis
        n = S.A.shape[0]
        Ii = np.linalg.inv(np.eye(n) + S.A)
        Ac = (S.A - np.eye(n)) @ Ii
        Bc = math.sqrt(2) * Ii @ S.B
        Cc = math.sqrt(2) * S.C @ Ii
        Dc = S.D - S.C @ Ii @ S.B
        return hinf_norm(StateSpace(Ac, Bc, Cc, Dc), rtol=1e-9).norm

    for point, ms, mt in (
        ("input", rob.ms_input, rob.mt_input),
        ("output", rob.ms_output, rob.mt_output),
    ):
        S = loop.sensitivity(point)
        T = StateSpace(S.A, S.B, -S.C, np.eye(2) - S.D, S.dt)
        assert ms == pytest.approx(dnorm(S), rel=1e-6)
        assert mt == pytest.approx(dnorm(T), rel=1e-6)


def test_mu_closed_form_against_brute_force_and_ab13md() -> None:
    """For Δ = diag(δ1, δ2) complex, μ(M) = max over θ of ρ(M·diag(1, e^{jθ})) (the lower
    bound is exact for complex structures) and slycot's ab13md upper bound."""
    from slycot import ab13md

    rng = np.random.default_rng(3)
    Ms = rng.standard_normal((40, 2, 2)) + 1j * rng.standard_normal((40, 2, 2))
    Ms[0] = np.diag([0.3, 2.0])  # diagonal: μ = max |m_ii|
    Ms[1] = [[0, 1], [0, 0]]  # nilpotent: μ = 0 while σ̄ = 1
    mu = M.mu_diag2(Ms)
    th = np.linspace(0, 2 * np.pi, 20001)
    for k, m in enumerate(Ms):
        U = np.zeros((th.size, 2, 2), dtype=complex)
        U[:, 0, 0] = 1
        U[:, 1, 1] = np.exp(1j * th)
        lower = np.max(np.abs(np.linalg.eigvals(m @ U)))
        assert mu[k] == pytest.approx(lower, rel=1e-6, abs=1e-12)
        if k > 1:
            ub = ab13md(m, np.array([1, 1]), np.array([2, 2]))[0]
            assert mu[k] == pytest.approx(ub, rel=1e-6)
        assert mu[k] <= np.linalg.norm(m, 2) * (1 + 1e-12)


def test_disk_gain_phase_formula() -> None:
    """α = 0.5: gain (1.25/0.75) = 4.437 dB, phase 2·atan(0.25) = 28.07° (Seiler et al.)."""
    g, p = M.disk_gain_phase(0.5)
    assert g == pytest.approx(20 * math.log10(1.25 / 0.75))
    assert p == pytest.approx(math.degrees(2 * math.atan(0.25)))
    assert M.disk_gain_phase(2.5) == (math.inf, 180.0)
    assert M.disk_gain_phase(0.0) == (0.0, 0.0)


# ------------------------------------------------------------------ sampling with delay
def test_sample_with_delay_against_fine_step_integration() -> None:
    """The modified-z sampling vs a simulation on Ts/40 substeps (exact ZOH per substep)
    with the inputs applied at the delayed instants (delays on the substep grid)."""
    lin = linearize(TRMSParams())
    A, B = lin.A, lin.B
    Ts, sub = 0.01, 40
    h = Ts / sub
    Eh = sla.expm(np.block([[A * h, B * h], [np.zeros((2, 8))]]))
    Ph, Gh = Eh[:6, :6], Eh[:6, 6:]
    rng = np.random.default_rng(0)
    u = rng.standard_normal((60, 2))
    for delays in ((0.0, 0.0), (0.01, 0.01), (0.0125, 0.0275), (0.003, 0.0)):
        Ad, Bd, _ = M.sample_with_delay(A, B, Ts, delays)
        xi = np.zeros(Ad.shape[0])
        x = np.zeros(6)
        lag = [round(d / h) for d in delays]
        for k in range(60):
            for s in range(sub):
                t = k * sub + s  # substep index; input j active = latest with k'·sub + lag <= t
                uj = [u[(t - lag[j]) // sub, j] if t - lag[j] >= 0 else 0.0 for j in (0, 1)]
                x = Ph @ x + Gh @ np.array(uj)
            xi = Ad @ xi + Bd @ u[k]
            np.testing.assert_allclose(xi[:6], x, rtol=1e-9, atol=1e-12)
    # no delay: python-control's ZOH
    Ad, Bd, nb = M.sample_with_delay(A, B, Ts, 0.0)
    Pz = ct.c2d(ct.ss(A, B, np.eye(6), 0), Ts, "zoh")
    assert nb == 0
    np.testing.assert_allclose(Ad, Pz.A, atol=1e-12)
    np.testing.assert_allclose(Bd, Pz.B, atol=1e-12)


def test_expm_batch_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    X = rng.standard_normal((30, 8, 8)) * rng.choice([0.01, 0.3, 3.0], size=(30, 1, 1))
    E = M.expm_batch(X)
    for k in range(30):
        np.testing.assert_allclose(E[k], sla.expm(X[k]), rtol=1e-10, atol=1e-12)


# ------------------------------------------------------------------ delay margin
def _run_delayed(art, delay_s: float, channel: int | None, T_s: float = 40.0, sub: int = 20):  # type: ignore[no-untyped-def]
    """The runtime Controller with the nonlinear 6-state plant (RK4 on Ts/sub substeps),
    small initial offsets (linear regime), saturation out of the way, the extra delay on
    u_channel (both for None) injected at substep resolution. Returns |angle| per sample."""
    p = TRMSParams()
    plant = Plant(p, 6)
    ctl = Controller(art, p, saturation_v=1e3)
    h = art.Ts / sub
    lag = [0, 0]
    for j in (0, 1) if channel is None else (channel,):
        lag[j] = round(delay_s / h)
    x = [1e-3, 0.0, 1e-3, 0.0, 0.0, 0.0]
    q: list[deque[tuple[int, float]]] = [deque(), deque()]
    applied = [0.0, 0.0]
    st = None
    env = []
    t_sub = 0
    for _ in range(round(T_s / art.Ts)):
        m = Measurement(x[0], x[2], x[1], x[3], x[4] * p.omega1_per_tau, x[5] * p.omega2_per_tau)
        if st is None:
            st = ctl.initial_state(m, (0.0, 0.0))
        st, out = ctl.step(st, m, (0.0, 0.0))
        for j in (0, 1):
            q[j].append((t_sub + lag[j], out.u[j]))
        for _s in range(sub):
            for j in (0, 1):
                while q[j] and q[j][0][0] <= t_sub:
                    applied[j] = q[j].popleft()[1]
            x = plant.step(x, applied, h, 1)
            t_sub += 1
        env.append(max(abs(x[0]), abs(x[2])))
    return np.array(env)


@pytest.mark.parametrize("channel", [1, None])
def test_delay_margin_by_injected_delay(art, rob, channel) -> None:  # type: ignore[no-untyped-def]
    """Decays with 92 % of the computed delay margin, grows with 108 % of it (the exact
    sampled loop's slowest mode is then ∓0.1 1/s: a factor 12 over the 25 s between
    the two windows compared)."""
    dm = rob.channel("input", "u2").delay_margin_s if channel == 1 else rob.common_delay_margin_s
    for f, grows in ((0.92, False), (1.08, True)):
        env = _run_delayed(art, f * dm, channel)
        ratio = env[-300:].max() / env[-2800:-2500].max()
        assert (ratio > 4.0) if grows else (ratio < 0.25), (f, ratio)


def test_delay_margin_accounts_for_the_modelled_delay(art, rob) -> None:  # type: ignore[no-untyped-def]
    """A loop that already has 10 ms of delay has 10 ms less margin."""
    dm10 = M.delay_margin(art, None, delay_s=0.01)
    assert dm10 == pytest.approx(rob.common_delay_margin_s - 0.01, abs=2e-5)


# ------------------------------------------------------------------ noise
def test_noise_to_control_against_a_long_noisy_simulation(art, rob) -> None:  # type: ignore[no-untyped-def]
    """0.1° white noise on both measured angles, runtime Controller + nonlinear plant,
    200 s: the std of the applied voltages within 4 % of the Lyapunov value."""
    p = TRMSParams()
    plant = Plant(p, 6)
    ctl = Controller(art, p, saturation_v=1e3)
    rng = np.random.default_rng(11)
    sd = M.PAPER_NOISE_RAD
    x = [0.0] * 6
    st = None
    n = 20000
    U = np.empty((n, 2))
    for k in range(n):
        e = rng.standard_normal(2) * sd
        m = Measurement(x[0] + e[0], x[2] + e[1], x[1], x[3], x[4] * 100.0, x[5] * 100.0)
        if st is None:
            st = ctl.initial_state(m, (0.0, 0.0))
        st, out = ctl.step(st, m, (0.0, 0.0))
        U[k] = out.u
        x = plant.step(x, out.u, art.Ts, 1)
    sim = U[500:].std(axis=0)
    assert rob.noise is not None
    np.testing.assert_allclose(sim, rob.noise.u_rms_v, rtol=0.04)


# ------------------------------------------------------------------ the box
def test_box_stability_finds_the_yaw_corners(art) -> None:  # type: ignore[no-untyped-def]
    """Issue 10: the corners with k2, b2 at +10 % and I2, T21, B1φ at −10 % are linearly
    unstable (mode near +0.2 ± 9.2j). On 2048 seeded corners exactly those are, and an
    unstable one is confirmed by python-control's closed loop (feedback of c2d models)."""
    b = M.box_stability(art, n_interior=200, max_corners=2048, seed=5)
    assert not b.all_corners and b.n_corners == 2048
    assert b.n_interior_unstable == 0
    pattern = {"k2": 1, "b2": 1, "I2": -1, "T21": -1, "B1_phi": -1}
    assert b.n_corners_unstable > 0
    assert 0.01 < b.n_corners_unstable / b.n_corners < 0.06  # 1/32 expected
    for c in b.unstable_corners:
        assert all(c[k] == v for k, v in pattern.items())
    assert b.worst_pole_s.real > 0 and 8.5 < abs(b.worst_pole_s.imag) < 10.0
    # independent closed loop of one unstable corner
    base = TRMSParams()
    corner = base.replace(
        **{k: getattr(base, k) * (1 + 0.1 * s) for k, s in b.unstable_corners[0].items()}
    )
    L_in, _ = _ct_loops(art, corner)
    cl = ct.feedback(L_in, np.eye(2))
    assert np.max(np.abs(cl.poles())) > 1.0
    # and the batched radius equals the one-plant loop for a few plants
    r1 = M.runtime_loop(art, corner).spectral_radius()
    rb, _ = M._batch_radius(M._parts(art), [corner, base], 6, 0.0)
    assert rb[0] == pytest.approx(r1, abs=1e-10)
    assert rb[1] == pytest.approx(M.runtime_loop(art).spectral_radius(), abs=1e-10)


def test_box_stability_with_delay_and_variant_7(art) -> None:  # type: ignore[no-untyped-def]
    """The batched path with a fractional delay equals the one-plant loop."""
    base = TRMSParams()
    p = base.replace(I2=0.021, k2=0.83, Tp=1.9)
    for variant in (6, 7):
        r1 = M.runtime_loop(art, p, 0.0135, variant).spectral_radius()
        rb, _ = M._batch_radius(M._parts(art), [p], variant, 0.0135)
        assert rb[0] == pytest.approx(r1, abs=1e-10)
