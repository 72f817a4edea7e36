#!/usr/bin/env python3
"""Build the rate-feedback MOI controller ``trms_hil/controllers/moi_rate.json``.

    python tools/rate_design.py [--out FILE] [--check FILE] [--angle-only]

What it builds
--------------
A 2-DOF H∞ controller on the NDI-decoupled design model, as the shipped ``moi.json``,
whose feedback also measures the two rates (issue 10, docs/design.md "Rate feedback
(session 6)"). The measurement is
``y_m = [θ + Wn n_θ; φ + Wn n_φ; θ̇ + Wn_rate n_θ̇; φ̇ + Wn_rate n_φ̇]`` and the law is
``u = u_ff + K([y; ẏ] − [y_ref; ẏ_ref])``, ẏ_ref being the reference model's derivative.
The artifact has 6 input columns ``e = [r_pitch, r_yaw, y_pitch, y_yaw, pitch_rate,
yaw_rate]`` and a design plant with the outputs ``[θ, φ, θ̇, φ̇]``.

Every step is the pipeline's (``trms_hil.design.pipeline``): the design model, its ZOH
sampling with the 10 ms design delay, the w-plane map, ``build_feedback_plant`` (the
angle rows; the rate rows are appended here), ``hinf_synthesize``, Tustin back, the
reference generator and the discrete 2-DOF assembly (here with the rate rows).

Inputs
------
The spec ``trms_hil/controllers/moi.toml`` (design options and the shipped point), with
the variables of the rate design point "es1" written over it. Those variables are
recorded in this script (``ES1_SPEC_VARIABLES``, ``ES1_WEIGHT_PATHS``, ``ES1_WN_RATE``), not
in a spec file: the spec format has no field for the rate-noise weight or the rate
measurement, and ``trms-hil design`` would build an angle-only controller from it. The
artifact records the same values (``point``, ``extra_weights``, ``rate_feedback``).

Reproducing the shipped artifact
--------------------------------
``python tools/rate_design.py --check trms_hil/controllers/moi_rate.json`` designs again
and prints the largest matrix change (relative, as ``tools/redesign_artifacts.py``); exit 1
if it exceeds 1e-9. ``--out FILE`` writes the artifact (``created_utc`` is left empty, so
the file is the same bytes on the same library versions). ``--angle-only`` builds the
shipped point without the rates through the same code, which gives ``moi.json``'s matrices
(check it with ``--angle-only --check trms_hil/controllers/moi.json``).

The design point came from a (1+6) evolution strategy (rate spike, branch ``rate-spike``)
over the 12 variables below, on 128 corners + 128 interior plants (seed 0) of the ±10 % box,
6- and 7-state, with the musts as constraints.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from redesign_artifacts import matrices_moved  # the same check as that tool's

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "trms_hil" / "controllers" / "moi.toml"

#: es1's spec variables (the others keep moi.toml's start values)
ES1_SPEC_VARIABLES: dict[str, float] = {
    "wb_pitch": 5.8960397719030535,
    "Ms": 3.0,
    "A": 0.03358498040479766,
    "wu_hf_pitch": 0.2344861175507109,
    "wu_lf": 0.01658790161366031,
    "wu_wc": 119.43522139128306,
    "gd_pitch": 0.284800445260002,
    "wb_yaw": 0.27530371877106435,
    "wu_wc_yaw": 50.01757582271309,
}
#: raw weight paths the spec has no variable for: the binomial pitch reference model
ES1_WEIGHT_PATHS: dict[str, Any] = {"M.0.shape": "binomial", "M.0.T_s": 0.15305843280389295}
#: constant rate-noise weights (rad/s per unit of w) of pitch and yaw
ES1_WN_RATE: tuple[float, float] = (0.0016088506843097144, 0.0028464668208996887)


def _weights(spec: Any, point: dict[str, float], paths: dict[str, Any]) -> Any:
    """``weights_at`` with the raw ``paths`` (e.g. ``"M.0.shape"``) written in."""
    from trms_hil.design.spec import table_at
    from trms_hil.design.weights import WeightSet

    tbl = table_at(spec, point)
    for path, val in paths.items():
        parts = path.split(".")
        d: Any = tbl
        for p in parts[:-1]:
            d = d[int(p)] if isinstance(d, list) else d[p]
        d[int(parts[-1]) if isinstance(d, list) else parts[-1]] = val
    return WeightSet.from_dict(tbl)


def rate_model(G: Any) -> Any:
    """The NDI design model with the outputs [θ, φ, θ̇, φ̇] (states 0, 2, 1, 3)."""
    from trms_hil.design.lti import StateSpace

    C = np.zeros((4, G.A.shape[0]))
    C[0, 0] = C[1, 2] = C[2, 1] = C[3, 3] = 1.0
    return StateSpace(G.A, G.B, C, np.zeros((4, 2)))


def feedback_plant_rate(Gsyn: Any, weights: Any, wn_rate: tuple[float, float]) -> Any:
    """The regulation problem with rate measurements.

    w = [d (2); n (2); n_r (2)], z = [Wp y; Wu u], y_m = [y + Wn n; ẏ + Wn_rate n_r]: the
    pipeline's ``build_feedback_plant`` on the angle rows of ``Gsyn`` plus the rate rows.
    Returns the plant, its number of measurements (4) and of controls (2).
    """
    from trms_hil.design.lti import StateSpace
    from trms_hil.design.plant import build_feedback_plant
    from trms_hil.design.weights import NoiseWeight, diag_ss

    Gy = StateSpace(Gsyn.A, Gsyn.B, Gsyn.C[:2], Gsyn.D[:2], Gsyn.dt)
    P = build_feedback_plant(Gy, weights).P
    n0, ng = P.nstates, Gsyn.nstates
    gi, _ = weights.gd_matrices()
    Cr, Dr = Gsyn.C[2:], Gsyn.D[2:]
    Wr = diag_ss([NoiseWeight(hf=float(w), lf=float(w), wc_rad_s=0.0).to_ss() for w in wn_rate])
    nr = Wr.nstates
    n = n0 + nr
    # P's inputs [d 2, n 2, u 2] -> [d 2, n 2, n_r 2, u 2]; outputs [z 4, y 2] -> [z 4, y_m 4]
    A = np.zeros((n, n))
    A[:n0, :n0] = P.A
    A[n0:, n0:] = Wr.A
    B = np.zeros((n, 8))
    B[:n0, :4] = P.B[:, :4]
    B[:n0, 6:] = P.B[:, 4:]
    B[n0:, 4:6] = Wr.B
    Crow = np.zeros((2, n))
    Crow[:, :ng] = Cr
    Crow[:, n0:] = Wr.C
    C = np.vstack([np.hstack([P.C, np.zeros((6, nr))]), Crow])
    D = np.zeros((8, 8))
    D[:6, :4] = P.D[:, :4]
    D[:6, 6:] = P.D[:, 4:]
    D[6:, 0:2] = Dr @ gi
    D[6:, 4:6] = Wr.D
    D[6:, 6:] = Dr
    return StateSpace(A, B, C, D), 4, 2


def generator_rate(G: Any, models: Any) -> Any:
    """``feedforward_generator``'s r -> [y_ref; u_ff] with ẏ_ref appended."""
    from trms_hil.design.lti import StateSpace
    from trms_hil.design.pipeline import feedforward_generator

    gen = feedforward_generator(G, models)
    Cy = gen.C[:2]
    Dyd = Cy @ gen.B
    if np.max(np.abs(Dyd)) != 0.0:
        raise ValueError("reference model with a direct feedthrough to ẏ_ref")
    return StateSpace(gen.A, gen.B, np.vstack([gen.C, Cy @ gen.A]), np.vstack([gen.D, Dyd]))


def design(
    variables: dict[str, float] | None = None,
    weight_paths: dict[str, Any] | None = None,
    wn_rate: tuple[float, float] | None = ES1_WN_RATE,
) -> Any:
    """The artifact at moi.toml's start point with ``variables`` and ``weight_paths``
    written over it; ``wn_rate`` None: angle-only (the pipeline's own functions)."""
    from sim.model import TRMSParams
    from trms_hil.design.discretize import c2d, check_discrete_loop
    from trms_hil.design.pipeline import (
        ArtifactInfo,
        design_model,
        feedforward_generator,
        make_artifact,
        sampled_design_model,
        to_wplane,
        two_dof_controller,
    )
    from trms_hil.design.plant import build_feedback_plant
    from trms_hil.design.spec import load_spec
    from trms_hil.design.synthesis import hinf_synthesize

    spec = load_spec(SPEC)
    point = spec.start_point()
    for k, v in (variables or {}).items():
        if k not in point:
            raise KeyError(f"{k!r} is not a variable of {SPEC.name}")
        point[k] = v
    opts = spec.options
    ws = _weights(spec, point, weight_paths or {})
    params = TRMSParams()
    model = design_model(opts.structure, params)
    G = model.G if wn_rate is None else rate_model(model.G)
    Gsyn = to_wplane(sampled_design_model(G, opts.Ts, opts.design_delay_s))
    if wn_rate is None:
        gp = build_feedback_plant(Gsyn, ws)
        P, ny, nu = gp.P, gp.ny, gp.nu
    else:
        P, ny, nu = feedback_plant_rate(Gsyn, ws, wn_rate)
    res = hinf_synthesize(P, ny, nu, opts.gamma_min, opts.gamma_max, opts.gamma_rtol,
                          opts.backoff)  # fmt: skip
    Kfb = c2d(res.K, opts.Ts, "tustin")
    if wn_rate is None:
        Kd = two_dof_controller(Kfb, feedforward_generator(model.G, ws.M), opts.Ts)
    else:
        # u_ff rows 2, 3; the feedback compares [y; ẏ] with [y_ref; ẏ_ref] (rows 0, 1, 4, 5)
        Kd = two_dof_controller(Kfb, generator_rate(model.G, ws.M), opts.Ts,
                                ref_rows=(0, 1, 4, 5), uff_rows=(2, 3))
    Gd = c2d(G, opts.Ts, "zoh")
    chk = check_discrete_loop(Kd, Gd)
    if not chk.stable:
        raise RuntimeError(f"discrete loop check failed: {chk}")
    info = ArtifactInfo(weights=ws.as_dict(), spec={}, extra={
        "synthesis": {"gamma_lower": res.gamma_lower, "iterations": res.iterations},
        "rate_feedback": None if wn_rate is None else {"Wn_rate": [str(w) for w in wn_rate]},
        "point": point, "extra_weights": weight_paths or {},
    })  # fmt: skip
    return make_artifact("hinf_moi", Kd, Gd, opts.structure, res.gamma, params, model.u0, info,
                         created_utc="")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--out", metavar="FILE", help="write the artifact")
    ap.add_argument(
        "--check",
        metavar="FILE",
        help="compare with FILE's matrices (exit 1 if moved by more than 1e-9)",
    )
    ap.add_argument(
        "--angle-only",
        action="store_true",
        help="the shipped point without rates (moi.json) through the same code",
    )
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from trms_hil.control.artifact import load_artifact, save_artifact

    if args.angle_only:
        art = design(None, None, None)
    else:
        art = design(ES1_SPEC_VARIABLES, ES1_WEIGHT_PATHS, ES1_WN_RATE)
    print(f"designed: order {art.A.shape[0]}, inputs {art.B.shape[1]}, gamma {art.gamma}")
    if args.out:
        save_artifact(art, args.out)
        print(f"written {args.out}")
    if args.check:
        ref = load_artifact(args.check, expected_Ts=0.01)
        dev = matrices_moved(ref, art)
        print(
            f"{args.check}: matrices moved {dev:.3g} (relative), gamma {ref.gamma} -> {art.gamma}"
        )
        return 1 if dev > 1e-9 else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
