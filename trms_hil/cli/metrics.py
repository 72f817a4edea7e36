"""``trms-hil metrics RUN_DIR|FILE.csv [--json]``: Table 5 metrics of a recorded run."""

from __future__ import annotations

import argparse
import json
import math


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``trms-hil metrics``."""
    parser.add_argument(
        "path",
        metavar="RUN_DIR|FILE",
        help="run directory, telemetry.arrows, or a CSV/Parquet with the export columns "
        "(t, ref_pitch, pitch, ref_yaw, yaw[, u1, u2]; s, rad, V)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--final-value",
        choices=("reference", "measured"),
        default="reference",
        help="steady-state value of a step: the new reference (default) or the measured tail mean",
    )
    parser.add_argument(
        "--band", type=float, default=0.02, help="settling band, fraction of the step (0.02)"
    )
    parser.add_argument(
        "--min-step",
        type=float,
        default=1e-3,
        help="smallest reference change that is a step [rad]",
    )


def _f(v: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if v is None or not math.isfinite(v) else fmt.format(v)


def run(args: argparse.Namespace) -> int:
    """Compute and print the metrics."""
    from trms_hil.core.errors import ConfigError, TrmsError
    from trms_hil.metrics import MetricsParams, metrics_from_columns
    from trms_hil.telemetry.export import load_columns

    try:
        params = MetricsParams(
            settling_band=args.band, final_value=args.final_value, min_step=args.min_step
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    columns = load_columns(args.path)
    try:
        result = metrics_from_columns(columns, params)
    except KeyError as exc:
        raise TrmsError(f"{args.path}: {exc.args[0]}") from None
    except ValueError as exc:
        raise TrmsError(f"{args.path}: {exc}") from None
    if args.json:
        print(json.dumps(result.to_json(), allow_nan=False))
        return 0
    print(f"Step-response metrics of {args.path} (mean over steps; worst in brackets)")
    header = f"{'axis':<6}{'steps':>6}{'rise [s]':>18}{'settling [s]':>20}{'overshoot [%]':>20}"
    print(header)
    print("-" * len(header))
    for axis in ("pitch", "yaw"):
        m = result.axis(axis)
        w = m.worst()
        print(
            f"{axis:<6}{len(m.steps):>6}"
            f"{_f(m.rise_time_s) + ' [' + _f(w['rise_time_s']) + ']':>18}"
            f"{_f(m.settling_time_s) + ' [' + _f(w['settling_time_s']) + ']':>20}"
            f"{_f(m.overshoot_pct) + ' [' + _f(w['overshoot_pct']) + ']':>20}"
        )
    for axis in ("pitch", "yaw"):
        m = result.axis(axis)
        if m.n_unsettled:
            print(f"{axis}: {m.n_unsettled} step(s) not settled within their segment")
    print()
    print(
        f"{'axis':<6}{'t0 [s]':>8}{'step [rad]':>11}{'rise':>8}{'settle':>8}{'OS %':>7}"
        f"{'e_ss [rad]':>12}{'IAE':>8}{'coupling':>10}"
    )
    for axis in ("pitch", "yaw"):
        for s in result.axis(axis).steps:
            print(
                f"{axis:<6}{s.t_start_s:>8.2f}{s.step_rad:>11.3f}{_f(s.rise_time_s):>8}"
                f"{_f(s.settling_time_s):>8}{_f(s.overshoot_pct):>7}"
                f"{_f(s.steady_state_error_rad, '{:.4f}'):>12}{_f(s.iae_rad_s, '{:.3f}'):>8}"
                f"{_f(s.coupling_peak_rad, '{:.4f}'):>10}"
            )
    return 0
