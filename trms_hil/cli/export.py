"""``trms-hil export RUN_DIR --csv FILE | --parquet FILE``: a run archive to CSV or Parquet."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``trms-hil export``."""
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run directory or telemetry.arrows")
    out = parser.add_mutually_exclusive_group(required=True)
    out.add_argument(
        "--csv",
        metavar="FILE",
        help="CSV: t, ref_pitch, pitch, ref_yaw, yaw, u1, u2 (s, rad, V), then the rest",
    )
    out.add_argument("--parquet", metavar="FILE", help="Parquet with the archive schema")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Export the run (exit 2 with one line for bad input)."""
    from trms_hil.cli.paths import check_output_file
    from trms_hil.core.errors import TrmsError
    from trms_hil.telemetry.archive import read_run
    from trms_hil.telemetry.export import export_csv, export_parquet

    option, target = ("--csv", args.csv) if args.csv else ("--parquet", args.parquet)
    out = check_output_file(target, option)
    r = read_run(args.run_dir)
    if r.n_rows == 0:
        why = f" ({'; '.join(r.notes)})" if r.notes else ""
        raise TrmsError(f"{args.run_dir}: no rows to export{why}")
    try:
        if args.csv:
            rows, path, fmt = export_csv(r, out), out, "csv"
        else:
            rows, path, fmt = export_parquet(r, out), out, "parquet"
    except OSError as exc:
        raise TrmsError(f"{option} {out}: cannot write ({exc.strerror or exc})") from None
    if args.json:
        print(
            json.dumps({"format": fmt, "path": str(path), "rows": rows, "truncated": r.truncated})
        )
    else:
        note = " (archive was truncated: complete batches only)" if r.truncated else ""
        print(f"wrote {rows} rows to {path}{note}")
    return 0
