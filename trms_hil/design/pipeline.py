"""From weights to a verified, discretized controller and its artifact.

``design_hinf(weights, options)``: design model (NDI-decoupled or plain linearization) ->
generalized plant -> γ iteration -> verification -> discretization (Tustin/ZOH) ->
discrete closed-loop check. With rate feedback (``weights.Wn_rate`` set) the design model
also outputs the rates (:func:`with_rate_outputs`), the feedback plant measures them
(``plant.build_rate_feedback_plant``) and the controller reads ``e = [r; y; θ̇, φ̇]``. ``make_artifact(...)`` turns any designed controller into the
control helper's :class:`~trms_hil.control.artifact.ControllerArtifact`.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata as _md
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trms_hil.core.errors import ConfigError
from trms_hil.design.discretize import DiscreteCheck, c2d, check_discrete_loop
from trms_hil.design.lti import StateSpace
from trms_hil.design.plant import GeneralizedPlant, build_generalized_plant
from trms_hil.design.synthesis import HinfResult, SynthesisError, hinf_synthesize
from trms_hil.design.weights import WeightSet

__all__ = [
    "DesignOptions",
    "HinfDesign",
    "design_hinf",
    "design_model",
    "feedforward_generator",
    "library_versions",
    "make_artifact",
    "rate_feedforward_generator",
    "sampled_design_model",
    "to_wplane",
    "two_dof_controller",
    "with_rate_outputs",
]

LOOP_PERIOD_S = 0.01


@dataclass(frozen=True)
class DesignOptions:
    """Everything but the weights.

    Parameters
    ----------
    structure : str
        ``"ndi"`` (design on the NDI-decoupled model, the controller outputs the NDI's
        virtual input) or ``"linear"`` (plain linearization at the origin, u = u0 + K·e).
    Ts : float
        Loop period (s).
    discretization : str
        ``"tustin"`` or ``"zoh"``: the controller is designed in continuous time on the
        continuous design model and discretized. ``"wplane"``: exact discrete design: the
        ZOH-sampled design model (with ``design_delay_s``) is mapped to the w-plane
        ``w = (2/Ts)(z − 1)/(z + 1)``, the weights are read as w-plane transfer functions,
        and the controller is mapped back by the inverse (Tustin) map, so the discrete
        closed loop has exactly the designed γ (the bilinear map preserves the H∞ norm) and
        no controller pole lands near z = −1 from a fast continuous pole.
    prewarp_rad_s : float
        Tustin prewarping frequency; 0 for none (not with ``wplane``).
    design_delay_s : float
        Loop delay in the design model [s] (``wplane`` only): the plant sampled with the
        command reaching the motors this late (computation and transport), so the
        design's margins include it.
    two_dof : str
        ``"model_matching"``: the paper's 2-DOF problem (Eqs. 29-34; feedback and reference
        path from one synthesis). ``"feedforward"``: an explicit 2-DOF controller: the
        feedback from the regulation problem (the same generalized plant without its
        reference channel: ``w = [d; n]``, ``z = [Wp y; Wu u]``), the reference path the
        reference model M and the exact inverse of the design model on M's trajectory
        (``u = u_ff + K (y − M r)``); γ is the feedback's. M's order must be at least each
        output's relative degree (3: a Bessel M of order 4-6).
    gamma_min, gamma_max, gamma_rtol : float
        γ bisection bounds and relative tolerance.
    backoff : float
        Relative γ back-off for the final controller (tames its fastest poles).
    params : object
        Nominal ``sim.model.TRMSParams`` (None: the corrected defaults).
    """

    structure: str = "ndi"
    Ts: float = LOOP_PERIOD_S
    discretization: str = "tustin"
    prewarp_rad_s: float = 0.0
    design_delay_s: float = 0.0
    two_dof: str = "model_matching"
    gamma_min: float = 0.1
    gamma_max: float = 10.0
    gamma_rtol: float = 1e-3
    backoff: float = 0.0
    params: Any = None

    def __post_init__(self) -> None:
        if self.structure not in ("ndi", "linear"):
            raise ConfigError(
                f"design.structure: must be 'ndi' or 'linear' (got {self.structure!r})"
            )
        if self.discretization not in ("tustin", "zoh", "wplane"):
            raise ConfigError(
                "design.discretization: must be 'tustin', 'zoh' or 'wplane' "
                f"(got {self.discretization!r})"
            )
        if self.two_dof not in ("model_matching", "feedforward"):
            raise ConfigError(
                f"design.two_dof: must be 'model_matching' or 'feedforward' (got {self.two_dof!r})"
            )
        d = self.design_delay_s
        if not (isinstance(d, (int, float)) and math.isfinite(d) and 0 <= d < 1):
            raise ConfigError(f"design.design_delay_s: must be in [0, 1) s (got {d!r})")
        if d > 0 and self.discretization != "wplane":
            raise ConfigError("design.design_delay_s: needs discretization = 'wplane'")
        if self.prewarp_rad_s > 0 and self.discretization == "wplane":
            raise ConfigError("design.prewarp_rad_s: not with discretization = 'wplane'")
        for name in ("Ts", "gamma_min", "gamma_max", "gamma_rtol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"design.{name}: must be a finite number > 0 (got {v!r})")
        if not (0 <= self.backoff < 1):
            raise ConfigError(f"design.backoff: must be in [0, 1) (got {self.backoff!r})")
        if self.prewarp_rad_s < 0 or self.prewarp_rad_s * self.Ts >= math.pi:
            raise ConfigError("design.prewarp_rad_s: must be in [0, pi/Ts)")

    def nominal_params(self) -> Any:
        from sim.model import TRMSParams

        return self.params if self.params is not None else TRMSParams()


@dataclass(frozen=True)
class DesignModel:
    """Continuous design model and the input offset of the linear route."""

    G: StateSpace
    u0: tuple[float, float]


def design_model(structure: str, params: Any = None) -> DesignModel:
    """The continuous 2x2 design model of ``structure`` ("ndi" or "linear")."""
    from trms_hil.control.ndi import linear_design_model, ndi_design_model

    m = ndi_design_model(params) if structure == "ndi" else linear_design_model(params)
    u0 = np.asarray(m.u0, dtype=float)
    return DesignModel(StateSpace.make(m.A, m.B, m.C, m.D), (float(u0[0]), float(u0[1])))


@dataclass(frozen=True)
class HinfDesign:
    """A designed H∞ controller, continuous and discrete, with its checks."""

    weights: WeightSet
    options: DesignOptions
    model: DesignModel
    plant: GeneralizedPlant
    synthesis: HinfResult
    Kd: StateSpace
    Gd: StateSpace
    discrete: DiscreteCheck

    @property
    def gamma(self) -> float:
        return self.synthesis.gamma


def to_wplane(sys: StateSpace) -> StateSpace:
    """The w-plane image of a discrete system, ``w = (2/Ts)(z − 1)/(z + 1)``: the inverse
    of the Tustin map, so ``c2d(to_wplane(G), Ts, "tustin") == G`` and the frequency
    response at ``w = j(2/Ts)·tan(ωTs/2)`` is the discrete one at ω (H∞ norm preserved).
    Needs no eigenvalue of A at z = −1."""
    Ts = sys.dt
    if not Ts > 0:
        raise ValueError("to_wplane: needs a discrete system")
    c = 2.0 / Ts
    n = sys.nstates
    eye = np.eye(n)
    Ii = np.linalg.inv(eye + sys.A)
    return StateSpace(
        c * (sys.A - eye) @ Ii,
        math.sqrt(2 * c) * Ii @ sys.B,
        math.sqrt(2 * c) * sys.C @ Ii,
        sys.D - sys.C @ Ii @ sys.B,
    )


def sampled_design_model(G: StateSpace, Ts: float, delay_s: float = 0.0) -> StateSpace:
    """ZOH sampling of ``G`` (no feedthrough) with its input reaching the plant
    ``delay_s`` after the sample (whole periods and a fraction, exactly)."""
    from trms_hil.design.margins import sample_with_delay

    Ad, Bd, _ = sample_with_delay(G.A, G.B, Ts, delay_s)
    N = Ad.shape[0]
    C = np.hstack([G.C, np.zeros((G.noutputs, N - G.nstates))])
    return StateSpace(Ad, Bd, C, np.zeros((G.noutputs, G.ninputs)), Ts)


def feedforward_generator(G: StateSpace, models: Any) -> StateSpace:
    """Continuous ``r -> [y_ref; u_ff]`` for the exact model inverse on M's trajectory.

    ``G`` (2x2, no feedthrough) must have output relative degrees ``ρ1 + ρ2 = n``
    (the NDI and linear design models: 3 + 3 = 6, no zero dynamics). Then the state that
    produces ``y = y_ref`` is ``x = O⁻¹ [y_ref, ..., y_ref^(ρ-1)]`` (O stacks ``C_i A^k``)
    and ``u_ff = Ψ⁻¹ (y_ref^(ρ) − [C_i A^ρi] x)`` with ``Ψ = [C_i A^(ρi−1) B]``. The
    derivatives come from each reference model's chain states (``ReferenceModel`` of
    shape ``bessel`` or ``binomial``, order >= ρi; at order = ρi the highest one has a
    feedthrough of r).
    """
    A, B, C = G.A, G.B, G.C
    n = G.nstates
    rho = []
    for i in range(2):
        for k in range(1, n + 1):
            if np.max(np.abs(C[i] @ np.linalg.matrix_power(A, k - 1) @ B)) > 1e-12:
                rho.append(k)
                break
        else:
            raise ConfigError("feedforward: an output does not depend on the inputs")
    if sum(rho) != n:
        raise ConfigError(
            f"feedforward: relative degrees {rho} do not add up to the {n} states "
            "(zero dynamics: no exact model inverse)"
        )
    O = np.vstack([C[i] @ np.linalg.matrix_power(A, k) for i in range(2) for k in range(rho[i])])
    Psi = np.vstack([C[i] @ np.linalg.matrix_power(A, rho[i] - 1) @ B for i in range(2)])
    Crho = np.vstack([C[i] @ np.linalg.matrix_power(A, rho[i]) for i in range(2)])
    Oi = np.linalg.inv(O)
    Psii = np.linalg.inv(Psi)
    mats = []
    for i, m in enumerate(models):
        if getattr(m, "shape", "standard") not in ("bessel", "binomial") or m.order < rho[i]:
            raise ConfigError(
                f"feedforward: weights.M[{i}] needs shape = 'bessel' or 'binomial' and "
                f"order >= {rho[i]} "
                f"(the relative degree; got {getattr(m, 'shape', '?')!r}, order {m.order})"
            )
        mats.append(m.to_ss())
    nm = [M.nstates for M in mats]
    NF = sum(nm)
    AF = np.zeros((NF, NF))
    BF = np.zeros((NF, 2))
    # derivative rows: deriv[i][k] = (row over chain states, coefficient of r_i)
    Dx = np.zeros((n, NF))  # [y_i^(k)] k < rho_i, stacked like O
    Dr = np.zeros((2, NF))  # y_i^(rho_i) from the states
    Drr = np.zeros((2, 2))  # ... and from r
    Cy = np.zeros((2, NF))
    off = 0
    row = 0
    for i, M in enumerate(mats):
        k_i = nm[i]
        sl = slice(off, off + k_i)
        AF[sl, sl] = M.A
        BF[sl, i] = M.B[:, 0]
        Cy[i, off] = 1.0
        for k in range(rho[i]):
            Dx[row + k, off + k] = 1.0
        if rho[i] < k_i:
            Dr[i, off + rho[i]] = 1.0
        else:  # y^(n) = last row of the chain
            Dr[i, sl] = M.A[-1]
            Drr[i, i] = M.B[-1, 0]
        row += rho[i]
        off += k_i
    Xff = Oi @ Dx  # x_ff = Xff z
    Cu = Psii @ (Dr - Crho @ Xff)
    Du = Psii @ Drr
    return StateSpace(AF, BF, np.vstack([Cy, Cu]), np.vstack([np.zeros((2, 2)), Du]))


def with_rate_outputs(G: StateSpace) -> StateSpace:
    """``G`` (2 outputs [θ, φ], no feedthrough, relative degree > 1) with the rates
    appended: outputs ``[y; ẏ] = [C; C A] x`` (for the NDI and linear design models, whose
    state is [θ, θ̇, φ, φ̇, ...], the rows pick the states θ̇ and φ̇)."""
    if G.noutputs != 2 or np.max(np.abs(G.D)) != 0.0:
        raise ConfigError("rate feedback: the design model must have 2 outputs and no feedthrough")
    Cr = G.C @ G.A
    if np.max(np.abs(G.C @ G.B)) != 0.0:
        raise ConfigError("rate feedback: the rates of the design model depend on u directly")
    return StateSpace(G.A, G.B, np.vstack([G.C, Cr]), np.zeros((4, G.ninputs)), G.dt)


def rate_feedforward_generator(G: StateSpace, models: Any) -> StateSpace:
    """:func:`feedforward_generator`'s ``r -> [y_ref; u_ff]`` with ``ẏ_ref`` appended
    (outputs ``[y_ref; u_ff; ẏ_ref]``): the reference of the measured rates, the
    derivative of M's output (M has no feedthrough to ẏ_ref at order >= 2)."""
    gen = feedforward_generator(G, models)
    Cy = gen.C[:2]
    Dyd = Cy @ gen.B
    if np.max(np.abs(Dyd)) != 0.0:
        raise ConfigError("rate feedback: a reference model with a direct feedthrough to ẏ_ref")
    return StateSpace(gen.A, gen.B, np.vstack([gen.C, Cy @ gen.A]), np.vstack([gen.D, Dyd]))


def two_dof_controller(
    Kfb: StateSpace,
    generator: StateSpace,
    Ts: float,
    ref_rows: Sequence[int] = (0, 1),
    uff_rows: Sequence[int] = (2, 3),
) -> StateSpace:
    """Discrete ``[r; y] -> u`` of ``u = u_ff + Kfb (y − y_ref)``.

    The generator (:func:`feedforward_generator`) is sampled exactly for a reference held
    between samples (ZOH); its ``u_ff`` is read half a period ahead, the mean of the
    continuous feedforward over the period the voltage is held. ``Kfb`` (discrete, from
    the regulation problem) maps the measurement to u with its sign included.
    ``ref_rows`` / ``uff_rows``: the generator's outputs that are the measurement's
    reference (``y_ref``; with rate feedback ``[y_ref; ẏ_ref]``, rows (0, 1, 4, 5) of
    :func:`rate_feedforward_generator`) and ``u_ff``.
    """
    import scipy.linalg as sla

    F = c2d(generator, Ts, "zoh")
    n = generator.nstates
    E = np.zeros((n + 2, n + 2))
    E[:n, :n] = generator.A * (Ts / 2)
    E[:n, n:] = generator.B * (Ts / 2)
    X = sla.expm(E)
    ry, ru = list(ref_rows), list(uff_rows)
    Cy, Dy = F.C[ry], F.D[ry]
    Cu = generator.C[ru] @ X[:n, :n]
    Du = generator.C[ru] @ X[:n, n:] + generator.D[ru]
    nK = Kfb.nstates
    Ac = np.block([[F.A, np.zeros((n, nK))], [-Kfb.B @ Cy, Kfb.A]])
    Bc = np.block([[F.B, np.zeros((n, Kfb.B.shape[1]))], [-Kfb.B @ Dy, Kfb.B]])
    Cc = np.hstack([Cu - Kfb.D @ Cy, Kfb.C])
    Dc = np.hstack([Du - Kfb.D @ Dy, Kfb.D])
    return StateSpace(Ac, Bc, Cc, Dc, Ts)


def design_hinf(weights: WeightSet, options: DesignOptions | None = None) -> HinfDesign:
    """Synthesize, verify and discretize the 2-DOF H∞ controller (see :class:`DesignOptions`
    for ``discretization`` and ``two_dof``).

    With ``weights.Wn_rate`` set (rate feedback; ``two_dof = "feedforward"`` only) the
    design model outputs ``[θ, φ, θ̇, φ̇]`` (:func:`with_rate_outputs`; so does ``Gd``), the
    feedback is synthesized on ``plant.build_rate_feedback_plant`` and the 2-DOF controller
    compares ``[y; ẏ]`` with ``[y_ref; ẏ_ref]``: ``Kd`` maps ``e = [r; y; θ̇, φ̇]`` (6
    inputs) to u.

    Raises
    ------
    SynthesisError
        Synthesis or verification failed, or the discrete loop is unstable.
    ConfigError
        Rate feedback with ``two_dof`` other than ``"feedforward"``.
    """
    from trms_hil.design.plant import build_feedback_plant, build_rate_feedback_plant

    opts = options or DesignOptions()
    model = design_model(opts.structure, opts.nominal_params())
    rates = weights.Wn_rate is not None
    if rates and opts.two_dof != "feedforward":
        raise ConfigError(
            f"weights.Wn_rate: rate feedback needs design.two_dof = 'feedforward' "
            f"(got {opts.two_dof!r})"
        )
    G = with_rate_outputs(model.G) if rates else model.G
    if opts.discretization == "wplane":
        Gsyn = to_wplane(sampled_design_model(G, opts.Ts, opts.design_delay_s))
    else:
        Gsyn = G
    if rates:
        gen = rate_feedforward_generator(model.G, weights.M)
        gp = build_rate_feedback_plant(Gsyn, weights)
    elif opts.two_dof == "feedforward":
        gen = feedforward_generator(model.G, weights.M)
        gp = build_feedback_plant(Gsyn, weights)
    else:
        gp = build_generalized_plant(Gsyn, weights)
    res = hinf_synthesize(
        gp.P, gp.ny, gp.nu, opts.gamma_min, opts.gamma_max, opts.gamma_rtol, opts.backoff
    )
    if opts.discretization == "wplane":
        Kd = c2d(res.K, opts.Ts, "tustin")
    else:
        Kd = c2d(res.K, opts.Ts, opts.discretization, opts.prewarp_rad_s)
    if rates:  # u_ff rows 2, 3; the feedback compares [y; ẏ] with rows 0, 1, 4, 5
        Kd = two_dof_controller(Kd, gen, opts.Ts, ref_rows=(0, 1, 4, 5), uff_rows=(2, 3))
    elif opts.two_dof == "feedforward":
        Kd = two_dof_controller(Kd, gen, opts.Ts)
    Gd = c2d(G, opts.Ts, "zoh")
    chk = check_discrete_loop(Kd, Gd)
    if not chk.stable:
        raise SynthesisError(
            f"discretized controller fails at Ts={opts.Ts} s: controller spectral radius "
            f"{chk.controller_radius:.6g}, closed loop {chk.loop_radius:.6g} (must be < 1)"
        )
    return HinfDesign(weights, opts, model, gp, res, Kd, Gd, chk)


def library_versions() -> dict[str, str]:
    """Versions of the libraries a design depends on."""
    out: dict[str, str] = {}
    for name in ("numpy", "scipy", "slycot", "control", "trms-hil"):
        try:
            out[name] = _md.version(name)
        except _md.PackageNotFoundError:
            out[name] = "unknown"
    return out


@dataclass(frozen=True)
class ArtifactInfo:
    """Free-form parts of an artifact."""

    weights: dict[str, Any] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)
    achieved: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def make_artifact(
    kind: str,
    Kd: StateSpace,
    Gd: StateSpace,
    structure: str,
    gamma: float | None,
    params: Any,
    u0: tuple[float, float] = (0.0, 0.0),
    info: ArtifactInfo | None = None,
    pid: Any = None,
    created_utc: str | None = None,
) -> Any:
    """Build (and validate) a :class:`~trms_hil.control.artifact.ControllerArtifact`.

    Parameters
    ----------
    kind : str
        "hinf_moi", "hinf_lsc", "hinf_mixsyn" or "pid".
    Kd, Gd : StateSpace
        Discrete controller ([r; y] -> u, all signs included) and design plant.
    structure : str
        "ndi" or "linear".
    gamma : float or None
        Achieved H∞ norm (None for PID).
    params : sim.model.TRMSParams
        Nominal plant parameters (their hash goes into the artifact).
    created_utc : str, optional
        Timestamp; pass a fixed value for reproducible files.
    """
    from trms_hil.control.artifact import (
        AntiWindupSpec,
        ControllerArtifact,
        DesignPlant,
        validate_artifact,
    )
    from trms_hil.control.statespace import antiwindup_gain

    inf = info or ArtifactInfo()
    ts = created_utc
    if ts is None:
        ts = _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat()
    # the anti-windup gain stored with the controller: the runtime then solves no Riccati
    # equation (and imports no scipy) when it loads the artifact; the same function and
    # inputs as the runtime's own computation, so the same bits
    aw = AntiWindupSpec()
    if np.asarray(Kd.A).shape[0] > 0:
        aw = AntiWindupSpec(L=antiwindup_gain(Kd.A, Kd.C, aw.q, aw.r))
    art = ControllerArtifact(
        kind=kind,
        Ts=float(Kd.dt),
        A=np.array(Kd.A, dtype=float),
        B=np.array(Kd.B, dtype=float),
        C=np.array(Kd.C, dtype=float),
        D=np.array(Kd.D, dtype=float),
        design_plant=DesignPlant(
            A=np.array(Gd.A, dtype=float),
            B=np.array(Gd.B, dtype=float),
            C=np.array(Gd.C, dtype=float),
            D=np.array(Gd.D, dtype=float),
            extra={"Ts": float(Gd.dt), "discretization": "zoh", "structure": structure},
        ),
        gamma=None if gamma is None else float(gamma),
        structure=structure,
        u0=(float(u0[0]), float(u0[1])),
        pid=pid,
        antiwindup=aw,
        weights=inf.weights,
        spec=inf.spec,
        achieved=inf.achieved,
        plant_hash=params.hash(),
        versions=library_versions(),
        created_utc=ts,
        extra=dict(inf.extra),
    )
    validate_artifact(art, f"{kind} artifact")
    return art
