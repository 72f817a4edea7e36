#!/usr/bin/env python3
"""Regenerate the configuration tables of ``docs/service.md`` from the field specs.

    python tools/gen_service_doc.py          # rewrite the tables between the markers
    python tools/gen_service_doc.py --check  # exit 1 if they are stale

The tables sit between ``<!-- BEGIN config tables -->`` and ``<!-- END config tables -->``;
a test (tests/service/test_bad_input.py) checks they are current.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "service.md"
BEGIN, END = "<!-- BEGIN config tables -->", "<!-- END config tables -->"


def tables() -> str:
    sys.path.insert(0, str(ROOT))
    from sim.validate import field_table
    from trms_hil.runtime.service import (
        ActuatorsSection,
        GcsSection,
        LinkSection,
        LoopSection,
        TelemetrySection,
    )
    from trms_hil.runtime.state import SafetyLimits

    parts = []
    for name, cls in (("loop", LoopSection), ("safety", SafetyLimits), ("gcs", GcsSection),
                      ("link", LinkSection), ("telemetry", TelemetrySection),
                      ("actuators", ActuatorsSection)):  # fmt: skip
        parts.append(f"`[{name}]`\n\n{field_table(cls)}")
    return "\n".join(parts)


def render(doc: str) -> str:
    i, j = doc.index(BEGIN), doc.index(END)
    return doc[: i + len(BEGIN)] + "\n\n" + tables() + "\n" + doc[j:]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    doc = DOC.read_text()
    new = render(doc)
    if args.check:
        if new != doc:
            print(f"{DOC}: configuration tables are stale: run {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
