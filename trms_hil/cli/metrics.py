"""``trms-hil metrics RUN_DIR|FILE [--json]``: Table 5 metrics of a recorded run.

Reads a run directory (or its ``telemetry.arrows``), a Parquet export, or a text table of
your own (CSV, ``;``, tab, ``|`` or whitespace separated; sniffed). Only steps whose whole
window is RUNNING and recorded are measured; the others are listed with the reason
(definitions: :mod:`trms_hil.metrics`).

Exit codes: 0 steps measured from a complete file; 1 the data were read but no step could
be measured (none found, or all excluded), or the file is truncated (what it holds is
still printed); 2 bad input (unreadable file, missing column, bad option). One line on
stderr says why whenever the code is not 0.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

#: Suffixes read as Parquet / as a run archive; everything else is a text table.
_PARQUET = (".parquet", ".pq")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``trms-hil metrics``."""
    parser.add_argument(
        "path",
        metavar="RUN_DIR|FILE",
        help="run directory, telemetry.arrows, a Parquet export, or a text table (CSV ...) "
        "with columns t, ref_pitch, pitch, ref_yaw, yaw[, u1, u2, state] or as --columns "
        "names them; one axis is enough",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--columns",
        metavar="SIG=COL,...",
        help="which column of your file holds each signal, e.g. "
        "t=time_ms,ref_pitch=theta_ref,pitch=theta (signals: t, ref_pitch, pitch, ref_yaw, "
        "yaw, u1, u2, state; a file without a header names columns 0, 1, ...)",
    )
    parser.add_argument(
        "--time-unit", choices=("s", "ms", "us"), default=None,
        help="unit of the time column of a text table (default s)",
    )  # fmt: skip
    parser.add_argument(
        "--angle-unit", choices=("rad", "deg"), default=None,
        help="unit of references and angles of a text table (default rad)",
    )  # fmt: skip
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
    parser.add_argument(
        "--noise-sigma",
        metavar="SIGMA",
        default=None,
        help="angle noise of the sensor, 1 sigma (0.1deg, 1.75mrad, 0.00175 = rad): steps "
        "whose band is narrower than 5 sigma are judged on a smoothed signal; 0 turns that "
        "off; default: estimated per step from the data (the table shows it)",
    )
    parser.add_argument(
        "--paper",
        choices=("auto", "simulation", "rig", "none"),
        default="auto",
        help="the paper's figures to print beside ours: simulation (Table 4, Table 5 apart), "
        "rig (Table 5), none; auto: simulation for a demo run, else none",
    )


def _load(args: argparse.Namespace, params: Any) -> tuple[Any, bool, str | None]:
    """(RunMetrics, truncated, source) of the input."""
    from trms_hil.core.errors import TrmsError
    from trms_hil.metrics import (
        UserTableError,
        metrics_from_columns,
        metrics_from_run,
        parse_column_map,
        read_user_table,
    )
    from trms_hil.telemetry.archive import TELEMETRY_FILE, read_run

    p = Path(args.path)
    if not p.exists():
        raise TrmsError(f"{p}: no such run directory or file")
    suffix = p.suffix.lower()
    archive = p.is_dir() or suffix == ".arrows" or p.name == TELEMETRY_FILE
    text_opts = [o for o, v in (("--columns", args.columns), ("--time-unit", args.time_unit),
                                ("--angle-unit", args.angle_unit)) if v]  # fmt: skip
    if text_opts and (archive or suffix in _PARQUET):
        raise TrmsError(f"{text_opts[0]} applies to text tables; {p} carries its own names/units")
    try:
        if archive:
            run = read_run(p)
            sim = "demo_link" in run.metadata or str(run.metadata.get("link")).startswith("inproc")
            source = "simulation" if sim else None
            return metrics_from_run(run, params), run.truncated, source
        if suffix in _PARQUET:
            return (*_parquet(p, params), None)
        table = read_user_table(
            p,
            columns=parse_column_map(args.columns),
            time_unit=args.time_unit or "s",
            angle_unit=args.angle_unit or "rad",
        )
        for n in table.notes:
            print(f"trms-hil: warning: {n}", file=sys.stderr)
    except UserTableError as exc:
        raise TrmsError(str(exc)) from None
    except KeyError as exc:
        raise TrmsError(f"{p}: {exc.args[0]}") from None
    except ValueError as exc:
        raise TrmsError(f"{p}: {exc}") from None
    end = math.inf if table.truncated else None
    notes = ("text table truncated: last line dropped",) if table.truncated else ()
    try:
        result = metrics_from_columns(table.columns, params, end_s=end, notes=notes)
    except KeyError as exc:
        hint = "" if args.columns else "; name them with --columns SIG=COL,..."
        raise TrmsError(f"{p}: {exc.args[0]} (the file has {', '.join(table.header)}{hint})") \
            from None  # fmt: skip
    except ValueError as exc:
        raise TrmsError(f"{p}: {exc}") from None
    return result, table.truncated, None


def _parquet(p: Path, params: Any) -> tuple[Any, bool]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from trms_hil.core.errors import TrmsError
    from trms_hil.metrics import metrics_from_columns, run_end_s

    try:
        table = pq.read_table(str(p))
    except (pa.ArrowException, OSError) as exc:
        raise TrmsError(f"{p}: unreadable Parquet file: {' '.join(str(exc).split())}") from None
    meta: dict[str, Any] = {}
    raw = (table.schema.metadata or {}).get(b"trms_hil.run")
    if raw:
        try:
            value = json.loads(raw)
            meta = value if isinstance(value, dict) else {}
        except ValueError:
            meta = {}
    cols = {n: table.column(n).to_numpy(zero_copy_only=False) for n in table.column_names}
    return metrics_from_columns(cols, params, end_s=run_end_s(meta)), False


def run(args: argparse.Namespace) -> int:
    """Compute and print the metrics; exit code as in the module docstring."""
    from trms_hil.core.errors import ConfigError
    from trms_hil.metrics import MetricsParams, format_steps, format_table, parse_noise_sigma

    try:
        sigma = None if args.noise_sigma is None else parse_noise_sigma(args.noise_sigma)
        params = MetricsParams(
            settling_band=args.band, final_value=args.final_value, min_step=args.min_step,
            noise_sigma_rad=sigma,
        )  # fmt: skip
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    result, truncated, source = _load(args, params)
    if args.paper != "auto":
        source = None if args.paper == "none" else args.paper
    if args.json:
        out = result.to_json()
        out["truncated"] = truncated
        print(json.dumps(out, allow_nan=False))
    else:
        print(format_table(result, title=f"Table 5 of {args.path} (mean over the measured "
                                         "steps, worst in parentheses)", source=source))  # fmt: skip
        print()
        print(format_steps(result))
    problem = _problem(result, params, truncated)
    if problem:
        print(f"trms-hil: {problem}", file=sys.stderr)
        return 1
    return 0


def _problem(result: Any, params: Any, truncated: bool) -> str | None:
    """The one-line reason for exit 1, or None."""
    found = sum(len(result.axis(a).steps) + len(result.axis(a).excluded) for a in ("pitch", "yaw"))
    if found == 0:
        return (
            f"no step found: no reference changes by more than {params.min_step:g} rad "
            "(right reference column? see --columns, --min-step)"
        )
    if result.n_steps == 0:
        first = next(e for a in ("pitch", "yaw") for e in result.axis(a).excluded)
        return f"no step measured: {found} found, all excluded (first: {first.reason})"
    if truncated:
        return "file truncated: metrics of the complete part only (the cut window is excluded)"
    return None
