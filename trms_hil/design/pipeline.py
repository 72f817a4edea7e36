"""From weights to a verified, discretized controller and its artifact.

``design_hinf(weights, options)``: design model (NDI-decoupled or plain linearization) ->
generalized plant -> γ iteration -> verification -> discretization (Tustin/ZOH) ->
discrete closed-loop check. ``make_artifact(...)`` turns any designed controller into the
control helper's :class:`~trms_hil.control.artifact.ControllerArtifact`.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata as _md
import math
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
    "library_versions",
    "make_artifact",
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
        ``"tustin"`` or ``"zoh"`` for the controller.
    prewarp_rad_s : float
        Tustin prewarping frequency; 0 for none.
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
        if self.discretization not in ("tustin", "zoh"):
            raise ConfigError(
                f"design.discretization: must be 'tustin' or 'zoh' (got {self.discretization!r})"
            )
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


def design_hinf(weights: WeightSet, options: DesignOptions | None = None) -> HinfDesign:
    """Synthesize, verify and discretize the 2-DOF H∞ model-matching controller.

    Raises
    ------
    SynthesisError
        Synthesis or verification failed, or the discrete loop is unstable.
    """
    opts = options or DesignOptions()
    model = design_model(opts.structure, opts.nominal_params())
    gp = build_generalized_plant(model.G, weights)
    res = hinf_synthesize(
        gp.P, gp.ny, gp.nu, opts.gamma_min, opts.gamma_max, opts.gamma_rtol, opts.backoff
    )
    Kd = c2d(res.K, opts.Ts, opts.discretization, opts.prewarp_rad_s)
    Gd = c2d(model.G, opts.Ts, "zoh")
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
    from trms_hil.control.artifact import ControllerArtifact, DesignPlant, validate_artifact

    inf = info or ArtifactInfo()
    ts = created_utc
    if ts is None:
        ts = _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat()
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
