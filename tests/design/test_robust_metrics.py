"""Robustness metrics of phase 2 (trms_hil.design.margins sensor break, trms_hil.design.robust
box screen, the ``robust.*`` metrics of the MOI spec), each against an independent
computation: brute-force μ over the unitary structure, slycot's ab13md (full-block upper
bound), a loop assembled with python-control from the hand-linearized NDI, and the step
responses of single loops simulated with scipy.signal.dlsim.

Fixture ``data/moi_issue10.json``: the shipped ``moi.json`` as of commit 569a1a7 (the
controller issue 10 measured).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.signal as sig

import control as ct
from sim.model import TRMSParams, linearize
from trms_hil.control.artifact import load_artifact
from trms_hil.design import margins as M
from trms_hil.design.robust import BoxSet, box_steps

FIXTURE = Path(__file__).parent / "data" / "moi_issue10.json"
CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"


@pytest.fixture(scope="module")
def art():  # type: ignore[no-untyped-def]
    return load_artifact(FIXTURE)


# ------------------------------------------------------------------ μ, repeated scalars
def _brute_lower(m: np.ndarray, n: int = 20001) -> float:
    th = np.linspace(0, 2 * np.pi, n)
    X = np.broadcast_to(m, (n, 4, 4)).copy()
    X[:, 2:, :] *= np.exp(1j * th)[:, None, None]
    return float(np.max(np.abs(np.linalg.eigvals(X))))


def test_mu_repeated_bounds_against_brute_force_and_ab13md() -> None:
    """Δ = diag(δ1 I2, δ2 I2): brute-force max ρ(QM) over a fine grid of Q <= our lower
    bound (refined) <= our D-scaled upper bound <= slycot ab13md with two full 2x2 complex
    blocks (a larger uncertainty set) and <= the Osborne diagonal bound. For repeated
    scalars the D-scaled bound need not equal μ: on these random matrices they meet (1e-5)
    on 8 of 12; the others keep real gaps up to 6 % (the same bound from 40 random
    restarts of the minimization)."""
    from slycot import ab13md

    rng = np.random.default_rng(5)
    meet = 0
    for k in range(12):
        m = rng.standard_normal((4, 4)) + 1j * rng.standard_normal((4, 4))
        if k == 0:
            m = np.diag([0.5, 0.2, 1.5, 0.1]).astype(complex)  # μ = max |m_ii| per block ρ
        lo = float(M.mu_repeated_lower(m)[0])
        up, _ = M.mu_repeated_upper(m)
        brute = _brute_lower(m)
        full = ab13md(m, np.array([2, 2]), np.array([2, 2]))[0]
        assert brute <= lo * (1 + 1e-9)
        assert lo == pytest.approx(brute, rel=1e-6)
        assert lo <= up * (1 + 1e-9)
        assert up <= full * (1 + 1e-6)
        assert up <= float(M.osborne_bound(m)) * (1 + 1e-9)
        assert up <= lo * 1.07
        meet += up <= lo * (1 + 1e-5)
    assert meet >= 8
    assert M.mu_repeated_lower(np.diag([0.5, 0.2, 1.5, 0.1]))[0] == pytest.approx(1.5)


# ------------------------------------------------------------------ sensor break
def _sensor_loop_ct(art) -> ct.StateSpace:  # type: ignore[no-untyped-def]
    """The loop at the sensors built with python-control only: the plant (c2d ZOH of
    sim.model.linearize) with the NDI's rotor-speed feedback closed inside, broken at the
    measurements m = [θ, θ̇, φ, φ̇]; the NDI by hand (u1 = v1 + a·θ + b·θ̇, u2 = v2 + r·u1 +
    c'·τ1 with the formulas of test_margins) and the artifact's Ky on [θ, φ]."""
    p = TRMSParams()
    Ts = art.Ts
    lin = linearize(p)
    P = ct.c2d(ct.ss(lin.A, lin.B, np.eye(6), np.zeros((6, 2))), Ts, "zoh")
    c = p.kc * p.T0 / p.Tp * p.b1 / (p.b2 * p.k2)
    r = c * p.T21 * p.k1 / p.T11
    Nv = np.array([[1.0, 0.0], [r, 1.0]])
    a_th = p.T10 * p.Mg / (p.b1 * p.k1)
    b_th = p.T11 * p.Mg / (p.b1 * p.k1)
    Ntau = np.zeros((2, 6))
    Ntau[1, 4] = c * (p.T20 - p.T21 * p.T10 / p.T11)

    def g(Dm: np.ndarray) -> ct.StateSpace:
        return ct.ss([], [], [], Dm, Ts)

    Pin = ct.feedback(P, g(Ntau), sign=+1)  # rotor-speed terms stay inside
    Cm = np.zeros((4, 6))
    Cm[0, 0] = Cm[1, 1] = Cm[2, 2] = Cm[3, 3] = 1.0
    Ky = ct.ss(art.A, art.B[:, 2:], art.C, art.D[:, 2:], Ts)
    Sel = np.zeros((2, 4))
    Sel[0, 0] = Sel[1, 2] = 1.0
    Nm = np.zeros((2, 4))
    Nm[0, 0], Nm[0, 1] = a_th, b_th
    Nm[1] = r * Nm[0]
    Km = g(Nv) * Ky * g(Sel) + g(Nm)  # m -> u, positive feedback
    return -(g(Cm) * Pin * Km)


def test_sensor_margins_against_python_control_loop(art) -> None:  # type: ignore[no-untyped-def]
    """α at the sensors from an independently assembled loop: S = (I + L)^-1 on a dense
    grid, loop at a time 1/max ρ(S_ii − I/2) (exact for δ·I2), simultaneous 1/max over ω of
    the brute-force max ρ(Q(S − I/2))."""
    L = _sensor_loop_ct(art)
    w = np.logspace(-2, math.log10(math.pi / art.Ts * 0.9999), 1500)
    Lf = np.moveaxis(L(np.exp(1j * w * art.Ts)), -1, 0)
    S = np.linalg.inv(np.eye(4)[None] + Lf) - 0.5 * np.eye(4)
    loop = M.runtime_loop(art)
    chans, sim = M._sensor_channels(loop, M.frequency_grid(art.Ts))
    for i, c in enumerate(chans):
        blk = S[:, 2 * i : 2 * i + 2, 2 * i : 2 * i + 2]
        ref = 1.0 / np.max(np.abs(np.linalg.eigvals(blk)))
        assert c.disk_alpha == pytest.approx(ref, rel=2e-3)
        assert c.disk_alpha <= ref * (1 + 1e-6)
    th = np.linspace(0, 2 * np.pi, 361)
    Q = np.ones((th.size, 4), dtype=complex)
    Q[:, 2:] = np.exp(1j * th)[:, None]
    rho = np.max(np.abs(np.linalg.eigvals(Q[None, :, :, None] * S[:, None])), axis=-1)
    ref = 1.0 / rho.max()
    assert sim.alpha == pytest.approx(ref, rel=2e-3)
    assert sim.alpha <= ref * (1 + 1e-6)
    assert sim.alpha_max == pytest.approx(sim.alpha, rel=1e-6)  # the bounds meet
    assert sim.unstructured_alpha < sim.alpha


def test_angle_only_break_caps_ndi_margins() -> None:
    """Why the angle-only output break is harsh for an NDI loop: with the NDI's angle term
    gone (the break at δ = −1) its rate term alone destabilizes the pitch pendulum
    (eigenvalues 0.51 ± 1.37j); the sensor break scales both. Shipped PID: the angle-only
    pitch α is far below the sensor one."""
    p = TRMSParams()
    lin = linearize(p)
    b_th = p.T11 * p.Mg / (p.b1 * p.k1)
    A = lin.A.copy()
    A += lin.B[:, [0]] @ np.array([[0.0, b_th, 0, 0, 0, 0]])  # u1 = b·θ̇ only
    ev = np.linalg.eigvals(A[np.ix_([0, 1, 4], [0, 1, 4])])
    top = ev[np.argmax(ev.real)]
    assert top.real == pytest.approx(0.51, abs=0.01) and abs(top.imag) == pytest.approx(1.37, abs=0.01)
    rob = M.robustness(load_artifact(CONTROLLERS / "pid.json"), delay_margins=False)
    assert rob.channel("output", "pitch").disk_alpha < 0.5 * rob.channel("sensor", "pitch").disk_alpha


def test_sensor_equals_input_for_a_triangular_ndi_loop(art) -> None:  # type: ignore[no-untyped-def]
    """Diagonal Ky + NDI: u1 depends on the pitch signals only and u2 on pitch and yaw, so
    the loop is block triangular and both breaks give min(α_pitch, α_yaw)."""
    rob = M.robustness(art, delay_margins=False)
    assert rob.simultaneous_at("sensor").alpha == pytest.approx(
        rob.simultaneous_at("input").alpha, rel=1e-5
    )


# ------------------------------------------------------------------ the linear box screen
def test_box_steps_against_single_loops(art) -> None:  # type: ignore[no-untyped-def]
    """Batched responses = runtime_loop + scipy.signal.dlsim per plant, and the figures
    follow their definitions (band entered for good, overshoot, peaks)."""
    bs = BoxSet.from_box(4, 3, seed=2)
    st = box_steps(art, bs, duration_s=6.0)
    assert bs.labels[:3] == ("nominal", "corner:slow", "corner:fast")
    n = 600
    for k, p in enumerate(bs.params):
        cl = M.runtime_loop(art, p)
        assert st.radius[k] == pytest.approx(cl.spectral_radius(), rel=1e-12)
        if st.radius[k] >= 1:
            assert math.isinf(st.settling_s[k, 0])
            continue
        ref = cl.transfer("r", "y")
        up = cl.transfer("r", "u_p")
        for ax, amp in enumerate((0.2, 0.4)):
            u_in = np.zeros((n, 2))
            u_in[:, ax] = amp
            y = sig.dlsim((ref.A, ref.B, ref.C, ref.D, art.Ts), u_in)[1]
            u = sig.dlsim((up.A, up.B, up.C, up.D, art.Ts), u_in)[1]
            z = y[:, ax] / amp
            out = np.flatnonzero(np.abs(z - 1) >= 0.02)
            ts = (out[-1] + 1) * art.Ts if out[-1] + 1 < n else math.inf
            assert st.settling_s[k, ax] == pytest.approx(ts)
            assert st.overshoot_pct[k, ax] == pytest.approx(max(0.0, (z.max() - 1) * 100), abs=1e-9)
            assert st.u_peak_v[k, ax] == pytest.approx(np.max(np.abs(u[:, ax])), rel=1e-9)
            assert st.coupling_rad[k, ax] == pytest.approx(np.max(np.abs(y[:, 1 - ax])), rel=1e-9)
    ok = st.meets()
    s = st.summary()
    assert s["n_plants"] == 8 and s["fraction_meeting_spec"] == pytest.approx(ok.mean())
    assert s["n_unstable"] == int(np.sum(st.radius >= 1))


# ------------------------------------------------------------------ the spec's metrics
def test_robust_metrics_of_the_spec(art) -> None:  # type: ignore[no-untyped-def]
    """Every robust.* metric is the reciprocal or copy of the margins module's figure; a
    spec can bound them and bad settings are refused."""
    from trms_hil.core.errors import ConfigError
    from trms_hil.design.evaluate import LINEAR_METRICS, EvalSettings, known_metrics

    st = EvalSettings(linear_box_corners=4, linear_box_plants=4)
    v = LINEAR_METRICS.compute(art, ["robust_margins", "robust_box"], st)
    rob = M.robustness(art, delay_margins=False, sensor=False)
    assert v["robust.inv_sim_alpha.input"] == pytest.approx(1 / rob.simultaneous_at("input").alpha)
    assert v["robust.inv_loop_alpha.output"] == pytest.approx(
        1 / min(c.disk_alpha for c in rob.channels if c.point == "output"))  # fmt: skip
    assert v["robust.pitch.u_noise_v"] == pytest.approx(1.04, abs=0.01)
    assert v["robust.ms"] == pytest.approx(max(rob.ms_input, rob.ms_output))
    u1 = rob.channel("input", "u1")
    assert v["robust.inv_delay_margin_estimate"] >= 1 / 0.06  # the 44 ms loop
    assert u1.delay_margin_s != u1.delay_margin_s  # nan: not computed without delay margins
    bs = BoxSet.from_box(4, 4, seed=7)
    steps = box_steps(art, bs)
    assert v["robust.box.fail_fraction"] == pytest.approx(1 - steps.meets().mean())
    assert v["robust.box.worst_radius"] == pytest.approx(float(np.max(steps.radius)))
    names = known_metrics()
    for n in ("robust.inv_sim_alpha.sensor", "robust.inv_delay_margin", "robust.box.fail_fraction"):
        assert n in names
    with pytest.raises(ConfigError, match="robust_delay_s"):
        EvalSettings(robust_delay_s=-1.0)
    with pytest.raises(ConfigError, match="linear_box_variant"):
        EvalSettings(linear_box_variant=5)


# ------------------------------------------------------------------ analyze
def test_analyze_json_robustness_and_bad_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """``analyze --json`` carries the runtime-loop robustness (input, sensor, angle-only
    output), delay margins, noise-to-u, the box stability (6- and 7-state) and the box
    screen; ``--out FILE`` is one line and exit 2 before any work."""
    from trms_hil.cli import main

    bad = tmp_path / "file.txt"
    bad.write_text("x")
    assert main(["analyze", "--controller", str(FIXTURE), "--out", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--out" in err and "not a directory" in err
    assert main(["analyze", "--controller", str(FIXTURE), "--json", "--delay-s", "0.02"]) == 0
    res = __import__("json").loads(capsys.readouterr().out)
    rob = res["robustness"]
    assert {s["point"] for s in rob["simultaneous"]} == {"input", "output", "sensor"}
    u2 = next(c for c in rob["channels"] if c["point"] == "input" and c["channel"] == "u2")
    assert u2["delay_margin_s"] == pytest.approx(0.0442, abs=5e-4)  # the 44 ms
    assert rob["noise"]["u_rms_v"][0] == pytest.approx(1.04, abs=0.01)
    assert res["robustness_delay"]["delay_s"] == 0.02
    assert res["robustness_delay"]["simultaneous"][0]["alpha"] < rob["simultaneous"][0]["alpha"]
    for v in (6, 7):
        b = res["box"][f"stability_{v}"]
        assert b["n_corners"] == 1024 and b["n_interior"] == 1000
        assert b["n_corners_unstable"] > 0  # the unstable corners
    assert 0 < res["box"]["steps"]["fraction_meeting_spec"] < 1
