#!/usr/bin/env python3
"""Generate the firmware side of the TRMS wire.

    python tools/gen_firmware_c.py OUT_DIR            # C: MAVLink headers + CAN source
    python tools/gen_firmware_c.py --python           # regenerate the committed Python module

C output (into OUT_DIR):

- ``mavlink/``: the MAVLink 2 C headers of ``firmware_iface/mavlink/trms.xml`` (pymavlink
  mavgen, language C, wire protocol 2.0). Include ``mavlink/trms/mavlink.h``.
- ``can/trms_can.h``, ``can/trms_can.c``: ``cantools generate_c_source`` of
  ``firmware_iface/can/trms.dbc`` (pack/unpack functions per message).

``--python`` rewrites ``firmware_iface/mavlink/generated/trms.py`` (language Python3); a
test in tests/wire checks that the committed file equals a fresh generation.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DIALECT_XML = ROOT / "firmware_iface" / "mavlink" / "trms.xml"
DBC = ROOT / "firmware_iface" / "can" / "trms.dbc"
GENERATED_PY = ROOT / "firmware_iface" / "mavlink" / "generated" / "trms.py"
CAN_DB_NAME = "trms_can"


@dataclass(frozen=True)
class Generated:
    """Paths written by :func:`generate_c`."""

    mavlink_dir: Path
    mavlink_header: Path
    can_header: Path
    can_source: Path


def _mavgen(output: Path, language: str) -> None:
    from pymavlink.generator import mavgen

    opts = mavgen.Opts(str(output), wire_protocol="2.0", language=language, validate=True)
    with contextlib.redirect_stdout(io.StringIO()) as log:
        ok = mavgen.mavgen(opts, [str(DIALECT_XML)])
    if not ok:
        raise RuntimeError(f"mavgen {language} failed:\n{log.getvalue()}")


def generate_python(output: Path = GENERATED_PY) -> Path:
    """Generate the dialect's Python module (pymavlink mavgen, Python3) into ``output``."""
    output.parent.mkdir(parents=True, exist_ok=True)
    _mavgen(output, "Python3")
    return output


def generate_c(out_dir: Path) -> Generated:
    """Generate the MAVLink C headers and the CAN C source into ``out_dir``."""
    import cantools
    from cantools.database.can.c_source import generate

    mav_dir = out_dir / "mavlink"
    mav_dir.mkdir(parents=True, exist_ok=True)
    _mavgen(mav_dir, "C")
    can_dir = out_dir / "can"
    can_dir.mkdir(parents=True, exist_ok=True)
    db = cantools.database.load_file(str(DBC))
    header, source, _fuzz, _mk = generate(
        db,
        CAN_DB_NAME,
        f"{CAN_DB_NAME}.h",
        f"{CAN_DB_NAME}.c",
        f"{CAN_DB_NAME}_fuzzer.c",
        floating_point_numbers=True,
        use_round=True,
    )
    (can_dir / f"{CAN_DB_NAME}.h").write_text(header)
    (can_dir / f"{CAN_DB_NAME}.c").write_text(source)
    return Generated(
        mav_dir,
        mav_dir / "trms" / "mavlink.h",
        can_dir / f"{CAN_DB_NAME}.h",
        can_dir / f"{CAN_DB_NAME}.c",
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", nargs="?", type=Path, help="output directory for the C code")
    parser.add_argument(
        "--python", action="store_true", help="regenerate the committed Python module"
    )
    args = parser.parse_args(argv)
    if args.python:
        print(generate_python())
    if args.out_dir is not None:
        g = generate_c(args.out_dir)
        print(g.mavlink_header)
        print(g.can_header)
        print(g.can_source)
    if not args.python and args.out_dir is None:
        parser.error("give OUT_DIR and/or --python")
    return 0


if __name__ == "__main__":
    sys.exit(main())
