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
    """Export the run."""
    from trms_hil.telemetry.archive import read_run
    from trms_hil.telemetry.export import export_csv, export_parquet

    r = read_run(args.run_dir)
    if args.csv:
        rows, path, fmt = export_csv(r, args.csv), args.csv, "csv"
    else:
        rows, path, fmt = export_parquet(r, args.parquet), args.parquet, "parquet"
    if args.json:
        print(
            json.dumps({"format": fmt, "path": str(path), "rows": rows, "truncated": r.truncated})
        )
    else:
        note = " (archive was truncated: complete batches only)" if r.truncated else ""
        print(f"wrote {rows} rows to {path}{note}")
    return 0
