"""A candidate of the search: the spec's controller kind designed at a point.

:func:`design_from_spec` builds the MOI's 2-DOF H∞ model-matching controller (or a
baseline: loop shaping, mixed sensitivity, PID) with the spec's variables written into
its weights and returns the artifact and γ.
"""

from __future__ import annotations

from dataclasses import asdict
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


def _reference_path(K: StateSpace, tbl: dict[str, Any], model: Any, opts: DesignOptions,
                    where: str) -> StateSpace:  # fmt: skip
    """Discrete ``[r; y] -> u`` of a baseline's feedback ``u = K y`` (positive feedback,
    continuous) with its reference path: ``reference = "prefilter"`` (default): the 1-DOF
    loop on ``F r``, ``F = 1/(T s + 1)²`` (``prefilter_T_s``; 0: none); ``"feedforward"``:
    the reference model ``M`` (a table per axis, as ``weights.M``) and the exact inverse of
    the design model (the MOI's explicit 2-DOF, :func:`pipeline.two_dof_controller`)."""
    from trms_hil.design.pipeline import feedforward_generator, two_dof_controller
    from trms_hil.design.weights import ReferenceModel

    kind = tbl.get("reference", "prefilter")
    if kind == "prefilter":
        return c2d(_one_dof(K, float(tbl.get("prefilter_T_s", 0.0))), opts.Ts,
                   opts.discretization, opts.prewarp_rad_s)  # fmt: skip
    if kind != "feedforward":
        raise ConfigError(f"{where}.reference: 'prefilter' or 'feedforward' (got {kind!r})")
    ms = tbl.get("M")
    if isinstance(ms, dict):
        ms = [ms, ms]
    if not isinstance(ms, list):
        raise ConfigError(f"{where}.M: reference models (one table per axis) are needed")
    try:
        models = tuple(ReferenceModel(**m) for m in ms)
    except TypeError as exc:
        raise ConfigError(f"{where}.M: {exc}") from None
    if len(models) != 2:
        raise ConfigError(f"{where}.M: one table per axis (pitch, yaw)")
    gen = feedforward_generator(model.G, models)
    Kd = c2d(K, opts.Ts, "tustin", opts.prewarp_rad_s)
    return two_dof_controller(Kd, gen, opts.Ts)


def _rate_record(ws: WeightSet) -> dict[str, Any]:
    """The artifact's ``rate_feedback`` block: what the controller's inputs are and the
    rate-noise weights it was designed with (also in ``weights.Wn_rate``)."""
    assert ws.Wn_rate is not None
    return {
        "inputs": ["r_pitch", "r_yaw", "y_pitch", "y_yaw", "pitch_rate", "yaw_rate"],
        "design_plant_outputs": ["pitch", "yaw", "pitch_rate", "yaw_rate"],
        "Wn_rate": [w.hf if w.wc_rad_s == 0.0 or w.lf == w.hf else asdict(w) for w in ws.Wn_rate],
        "unit": "rad/s",
    }


def design_from_spec(spec: MOISpec, point: dict[str, float]) -> tuple[Any, float | None]:
    """Design the spec's controller kind at ``point``; returns (artifact, gamma)."""
    opts: DesignOptions = spec.options
    params = opts.nominal_params() if opts.params is not None else TRMSParams()
    info = ArtifactInfo(spec=dict(spec.raw), achieved={})
    if spec.kind == "hinf_moi":
        ws = weights_at(spec, point)
        d = design_hinf(ws, opts)
        extra: dict[str, Any] = {
            "synthesis": {
                "gamma_lower": d.synthesis.gamma_lower,
                "iterations": d.synthesis.iterations,
            }
        }
        if ws.Wn_rate is not None:
            extra["rate_feedback"] = _rate_record(ws)
        info = ArtifactInfo(weights=ws.as_dict(), spec=dict(spec.raw), extra=extra)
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
                lead_ratio=_pair(tbl.get("lead_ratio", 1.0), f"{where}.lead_ratio"),
                lead_w_rad_s=_pair(tbl.get("lead_w_rad_s", 1.0), f"{where}.lead_w_rad_s"),
            )
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
        r = lsc_design(model.G, w)
        Kd = _reference_path(r.K, tbl, model, opts, where)
        chk = check_discrete_loop(Kd, Gd)
        if not chk.stable:
            raise SynthesisError(
                f"loop shaping: discrete loop unstable (radius {chk.loop_radius:.6g})"
            )
        info = ArtifactInfo(
            weights={
                "W1": {"k": list(w.k), "z_rad_s": list(w.z_rad_s), "leak": w.leak,
                       "lead_ratio": list(w.lead_ratio), "lead_w_rad_s": list(w.lead_w_rad_s)},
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
        gdist = _pair(tbl.get("input_disturbance", 0.0), f"{where}.input_disturbance")
        r2 = mixsyn_design(model.G, ws.Wp, ws.Wu, float(tbl.get("shift", 1e-3)),
                           input_disturbance=gdist)  # fmt: skip
        # u = K e = K (r - y): the positive-feedback form of -K
        K = r2.K
        Kneg = StateSpace(K.A, K.B, -K.C, -K.D)
        Kd = _reference_path(Kneg, tbl, model, opts, where)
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
