#!/usr/bin/env python3
"""Generate ``trms_hil/telemetry/rows.py`` (the typed row records) from the schema.

    python tools/gen_telemetry_rows.py          # rewrite the committed module
    python tools/gen_telemetry_rows.py --check  # exit 1 if it is stale
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROWS_PY = ROOT / "trms_hil" / "telemetry" / "rows.py"


def source() -> str:
    """The module text for the current schema."""
    sys.path.insert(0, str(ROOT))
    from trms_hil.telemetry.schema import LOOP_SCHEMA

    return LOOP_SCHEMA.record_source("LoopRow", "LOOP_SCHEMA")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check that the file is current")
    args = ap.parse_args()
    text = source()
    if args.check:
        current = ROWS_PY.read_text() if ROWS_PY.exists() else ""
        if current != text:
            print(f"{ROWS_PY} is stale: run python tools/gen_telemetry_rows.py", file=sys.stderr)
            return 1
        return 0
    ROWS_PY.write_text(text)
    print(f"wrote {ROWS_PY}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
