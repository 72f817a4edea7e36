"""``trms-hil design --spec FILE --out FILE [--workers N] [--json]``: MOI design from a spec.

Runs the spec's search (or, with ``--no-search``, designs at the spec's ``[optimum]`` /
start values), prints every inequality with its bound, the achieved value and whether it
binds (stderr, rich), and writes the controller artifact.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--spec", required=True, help="MOI spec (TOML)")
    parser.add_argument("--out", required=True, help="controller artifact to write (JSON)")
    parser.add_argument(
        "--workers", type=int, default=None,
        help="LocalCluster worker processes on 127.0.0.1 (default: the spec's search.workers)",
    )
    parser.add_argument("--scheduler", metavar="ADDR",
                        help="run the nonlinear batches on a dask scheduler, e.g. tcp://HOST:8786")
    parser.add_argument(
        "--max-evaluations", type=int, default=None, help="override the search budget"
    )
    parser.add_argument(
        "--no-search", action="store_true", help="design at the spec's optimum/start point"
    )
    parser.add_argument("--history", metavar="FILE",
                        help="write every evaluated candidate (point, objective, values) as JSON lines")  # fmt: skip
    parser.add_argument("--complete", action="store_true",
                        help="evaluate every trial completely (the search is the same; its "
                        "history rows then carry every value, e.g. for tools/moi_pareto.py)")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from trms_hil.control.artifact import save_artifact
    from trms_hil.core.errors import ConfigError
    from trms_hil.design.moi import load_spec, print_report, run_moi

    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers must be >= 1")
    if args.max_evaluations is not None and args.max_evaluations < 1:
        raise ConfigError("--max-evaluations must be >= 1")
    if args.history:
        from trms_hil.cli.paths import check_output_file

        check_output_file(args.history, "--history")
    spec = load_spec(args.spec)
    if args.no_search:
        spec = replace(spec, search=replace(spec.search, method="none"))
    progress = None
    prog_ctx = None
    if not args.quiet and sys.stderr.isatty():
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        prog_ctx = Progress(
            TextColumn("MOI"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} evaluations"),
            TextColumn("best worst-ratio {task.fields[best]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            transient=True,
        )
        budget = 1 if args.no_search else (args.max_evaluations or spec.search.max_evaluations)
        task = prog_ctx.add_task("moi", total=budget, best="-")

        def progress(done: int, total: int, best: float) -> None:
            prog_ctx.update(task, completed=done, total=total, best=f"{best:.3f}")

        prog_ctx.start()
    elif not args.quiet:

        def progress(done: int, total: int, best: float) -> None:
            print(f"MOI: {done}/{total} evaluations, best worst-ratio {best:.3f}", file=sys.stderr)

    hist = open(args.history, "w", encoding="utf-8") if args.history else None
    record = None
    if hist is not None:
        import math

        def clean(v: object) -> object:
            return v if not isinstance(v, float) or math.isfinite(v) else None

        def record(rec: dict[str, Any]) -> None:  # one line per candidate, as it is done
            row = {**rec, "objective": clean(float(rec["objective"])),
                   "values": {k: clean(float(x)) for k, x in rec["values"].items()}}  # fmt: skip
            hist.write(json.dumps(row, allow_nan=False) + "\n")
            hist.flush()

    try:
        res = run_moi(spec, workers=args.workers, progress=progress,
                      max_evaluations=args.max_evaluations, scheduler=args.scheduler,
                      record=record, lazy=not args.complete)  # fmt: skip
    finally:
        if prog_ctx is not None:
            prog_ctx.stop()
        if hist is not None:
            hist.close()
    save_artifact(res.artifact, args.out)
    if not args.quiet:
        print_report(res)
    if args.json:
        out = res.summary()
        out["out"] = str(args.out)
        out["gamma"] = res.artifact.gamma
        out["kind"] = res.artifact.kind
        print(json.dumps(out, allow_nan=False))
    return 0
