#!/usr/bin/env python3
"""Benchmarks: ``python tools/bench.py GROUP [GROUP ...] --json``.

Each group lives in ``tools/bench_<group>.py`` and provides ``run() -> dict``; this
dispatcher prints one JSON object per group (one line each with ``--json``). BLAS is
limited to one thread, as in the service.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

GROUPS = ("sim", "wire", "control", "design", "telemetry", "loop", "campaign")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("groups", nargs="+", choices=(*GROUPS, "all"), metavar="GROUP",
                    help=f"one of {', '.join(GROUPS)} or all")
    ap.add_argument("--json", action="store_true", help="print one JSON object per group")
    ap.add_argument("--long", action="store_true",
                    help="the long figures of the groups that have them (loop: a 10-min run)")
    args = ap.parse_args()
    groups = GROUPS if "all" in args.groups else args.groups
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        for g in groups:
            try:
                mod = importlib.import_module(f"bench_{g}")
            except ModuleNotFoundError as exc:
                print(f"bench: group {g!r} is not available ({exc})", file=sys.stderr)
                return 2
            kwargs = {"long": True} if args.long and "long" in inspect.signature(mod.run).parameters else {}
            result = {"group": g, **mod.run(**kwargs)}
            if args.json:
                print(json.dumps(result), flush=True)
            else:
                for k, v in result.items():
                    print(f"{k:32s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
