"""A candidate of the search: the spec's controller kind designed at a point.

:func:`design_from_spec` builds the MOI's 2-DOF H∞ model-matching controller (or a
baseline: loop shaping, mixed sensitivity, PID) with the spec's variables written into
its weights and returns the artifact and γ.
"""

from __future__ import annotations

from typing import Any

from sim.model import TRMSParams
from trms_hil.core.errors import ConfigError
from trms_hil.design.baselines import (
    LoopShapingWeights,
    _one_dof,
    _pair,
    lsc_design,
    mixsyn_design,
    pid_design,
)
from trms_hil.design.discretize import c2d, check_discrete_loop
from trms_hil.design.lti import StateSpace
from trms_hil.design.pipeline import (
    ArtifactInfo,
    DesignOptions,
    design_hinf,
    design_model,
    make_artifact,
)
from trms_hil.design.spec import MOISpec, table_at, weights_at
from trms_hil.design.synthesis import SynthesisError
from trms_hil.design.weights import WeightSet

__all__ = ["design_from_spec"]


def design_from_spec(spec: MOISpec, point: dict[str, float]) -> tuple[Any, float | None]:
    """Design the spec's controller kind at ``point``; returns (artifact, gamma)."""
    opts: DesignOptions = spec.options
    params = opts.nominal_params() if opts.params is not None else TRMSParams()
    info = ArtifactInfo(spec=dict(spec.raw), achieved={})
    if spec.kind == "hinf_moi":
        ws = weights_at(spec, point)
        d = design_hinf(ws, opts)
        info = ArtifactInfo(
            weights=ws.as_dict(),
            spec=dict(spec.raw),
            extra={
                "synthesis": {
                    "gamma_lower": d.synthesis.gamma_lower,
                    "iterations": d.synthesis.iterations,
                }
            },
        )
        art = make_artifact(
            "hinf_moi",
            d.Kd,
            d.Gd,
            opts.structure,
            d.gamma,
            params,
            d.model.u0,
            info,
            created_utc="",
        )
        return art, d.gamma
    tbl = table_at(spec, point)
    model = design_model(opts.structure, params)
    Gd = c2d(model.G, opts.Ts, "zoh")
    where = f"{spec.source}: design.{spec.kind}"
    if spec.kind == "hinf_lsc":
        try:
            w = LoopShapingWeights(
                k=_pair(tbl.get("k", 1.0), f"{where}.k"),
                z_rad_s=_pair(tbl.get("z_rad_s", 1.0), f"{where}.z_rad_s"),
                leak=float(tbl.get("leak", 1e-3)),
                w2=_pair(tbl.get("w2", 1.0), f"{where}.w2"),
                alpha=float(tbl.get("alpha", 0.1)),
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
        r = lsc_design(model.G, w)
        Kd = c2d(
            _one_dof(r.K, float(tbl.get("prefilter_T_s", 0.0))),
            opts.Ts,
            opts.discretization,
            opts.prewarp_rad_s,
        )
        chk = check_discrete_loop(Kd, Gd)
        if not chk.stable:
            raise SynthesisError(
                f"loop shaping: discrete loop unstable (radius {chk.loop_radius:.6g})"
            )
        info = ArtifactInfo(
            weights={
                "W1": {"k": list(w.k), "z_rad_s": list(w.z_rad_s), "leak": w.leak},
                "W2": list(w.w2),
                "alpha": w.alpha,
            },
            spec=dict(spec.raw),
            extra={
                "loop_shaping": {
                    "gamma_min": r.gamma_min,
                    "gamma": r.gamma,
                    "epsilon": r.epsilon,
                    "b_max": r.b_max,
                }
            },
        )
        art = make_artifact(
            "hinf_lsc", Kd, Gd, opts.structure, r.gamma, params, model.u0, info, created_utc=""
        )
        return art, r.gamma
    if spec.kind == "hinf_mixsyn":
        ws = WeightSet.from_dict({"Wp": tbl.get("W1"), "Wu": tbl.get("W2")})
        r2 = mixsyn_design(model.G, ws.Wp, ws.Wu, float(tbl.get("shift", 1e-3)))
        # u = K e = K (r - y)
        # u = K e = K (r - y): the positive-feedback form of -K
        K = r2.K
        Kneg = StateSpace(K.A, K.B, -K.C, -K.D)
        Kd = c2d(
            _one_dof(Kneg, float(tbl.get("prefilter_T_s", 0.0))),
            opts.Ts,
            opts.discretization,
            opts.prewarp_rad_s,
        )
        chk = check_discrete_loop(Kd, Gd)
        if not chk.stable:
            raise SynthesisError(
                f"mixed sensitivity: discrete loop unstable (radius {chk.loop_radius:.6g})"
            )
        info = ArtifactInfo(
            weights={"W1": [w.__dict__ for w in ws.Wp], "W2": [w.__dict__ for w in ws.Wu]},
            spec=dict(spec.raw),
        )
        art = make_artifact(
            "hinf_mixsyn", Kd, Gd, opts.structure, r2.gamma, params, model.u0, info, created_utc=""
        )
        return art, r2.gamma
    if spec.kind == "pid":
        return pid_design(tbl, opts, params, Gd, model.u0, spec), None
    raise ConfigError(f"{spec.source}: design.kind {spec.kind!r} not supported")
