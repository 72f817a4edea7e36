"""``trms-hil log``: raw traffic logs.

    trms-hil log dump FILE.tlog|FILE.log [--type NAME ...] [--limit N] [--json]
    trms-hil log dialect [--install] [--json]

``dump`` decodes every record of a MAVLink ``.tlog`` with the project's dialect
(``firmware_iface/mavlink``: the TRMS messages and all of common.xml) and every frame of
a candump ``.log`` with ``trms.dbc``. TRMS messages get their SI values beside the wire
counts. ``dialect`` says how to make pymavlink's own tools (``mavlogdump.py``,
``MAVProxy``) decode the TRMS messages, and ``--install`` does it: it copies the
committed generated module into pymavlink's ``dialects/v20`` so that ``MAVLINK20=1
mavlogdump.py --dialect trms FILE.tlog`` works.

Exit codes: 0 decoded (bad records are counted and reported, not fatal); 2 bad input (no
such file, unknown file type, nothing decodable in it).
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: plausibility window of a tlog timestamp around the first one (for resynchronization)
_RESYNC_WINDOW_US = 86_400 * 10**6 * 366
_TS = struct.Struct(">Q")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``trms-hil log``."""
    sub = parser.add_subparsers(dest="log_command", metavar="SUBCOMMAND")
    sub.required = True
    d = sub.add_parser("dump", help="decode a .tlog (MAVLink) or candump .log (CAN)",
                       description="Decode every record of a MAVLink .tlog or a candump .log "
                       "with the TRMS dialect / DBC.")  # fmt: skip
    d.add_argument("file", metavar="FILE", help=".tlog (MAVLink) or .log (candump -l)")
    d.add_argument("--type", action="append", metavar="NAME", default=None,
                   help="only these message names (repeatable), e.g. TRMS_SENSOR")  # fmt: skip
    d.add_argument("--limit", type=int, default=None, metavar="N",
                   help="print at most N messages (the counts cover the whole file)")  # fmt: skip
    d.add_argument("--json", action="store_true",
                   help="one JSON object: counts and the messages")  # fmt: skip
    d.set_defaults(_log_run=_dump)
    g = sub.add_parser("dialect", help="make mavlogdump.py / MAVProxy decode the TRMS messages",
                       description="Where the TRMS dialect lives and how pymavlink's tools "
                       "find it.")  # fmt: skip
    g.add_argument("--install", action="store_true",
                   help="copy the generated dialect module into pymavlink's dialects/v20")  # fmt: skip
    g.add_argument("--json", action="store_true", help="print one JSON object")
    g.set_defaults(_log_run=_dialect)


def run(args: argparse.Namespace) -> int:
    """Dispatch to the sub-command."""
    return int(args._log_run(args))


# ----------------------------------------------------------------------------- decoding
@dataclass
class DumpResult:
    """What a dump found: messages (dicts) and counters."""

    kind: str
    messages: list[dict[str, Any]] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)
    bad: int = 0
    #: frames with a message id outside the dialect: pymavlink cannot check their CRC
    #: (no CRC_EXTRA), so they are counted and not shown (random bytes often look like one)
    unknown_ids: int = 0
    truncated_tail: bool = False
    notes: list[str] = field(default_factory=list)

    def to_json(self, path: Path) -> dict[str, Any]:
        """The JSON object of ``--json``."""
        return {
            "file": str(path),
            "kind": self.kind,
            "n_messages": sum(self.counts.values()),
            "counts": dict(sorted(self.counts.items())),
            "bad_records": self.bad,
            "unknown_id_frames": self.unknown_ids,
            "truncated_tail": self.truncated_tail,
            "notes": self.notes,
            "messages": self.messages,
        }


def _jsonable(v: Any) -> Any:
    if isinstance(v, (bytes, bytearray)):
        return v.hex()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (int, float, str, bool)) or v is None:
        return v
    return str(v)


def _si_of(name: str, fields: dict[str, Any]) -> dict[str, float]:
    """SI values of the TRMS messages' wire counts (firmware_iface.units)."""
    from firmware_iface.units import MAV_ANGLE, MAV_RATE, MAV_ROTOR, MAV_VOLTAGE

    if name == "TRMS_SENSOR":
        return {
            "pitch_rad": MAV_ANGLE.from_counts(fields["pitch"]),
            "yaw_rad": MAV_ANGLE.from_counts(fields["yaw"]),
            "pitch_rate_rad_s": MAV_RATE.from_counts(fields["pitch_rate"]),
            "yaw_rate_rad_s": MAV_RATE.from_counts(fields["yaw_rate"]),
            "main_rotor_rad_s": MAV_ROTOR.from_counts(fields["main_rotor"]),
            "tail_rotor_rad_s": MAV_ROTOR.from_counts(fields["tail_rotor"]),
            "rig_time_s": fields["time_us"] * 1e-6,
        }
    if name == "TRMS_ACTUATOR":
        return {
            "u1_v": MAV_VOLTAGE.from_counts(fields["u1"]),
            "u2_v": MAV_VOLTAGE.from_counts(fields["u2"]),
        }
    return {}


def _frame_len(buf: bytes, i: int) -> int | None:
    """Length of the MAVLink frame starting at ``buf[i]`` (None: no start marker)."""
    if i + 2 > len(buf):
        return None
    stx = buf[i]
    if stx == 0xFD:
        if i + 3 > len(buf):
            return None
        signed = 13 if buf[i + 2] & 0x01 else 0
        return 10 + buf[i + 1] + 2 + signed
    if stx == 0xFE:
        return 6 + buf[i + 1] + 2
    return None


def iter_tlog(data: bytes) -> Iterator[tuple[int | None, bytes | None, int]]:
    """Yield ``(t_us, frame, offset)`` per record; ``frame`` None for a bad record.

    After a bad record the scan resynchronizes at the next offset holding a plausible
    timestamp followed by a MAVLink start marker.
    """
    i, n = 0, len(data)
    t_first: int | None = None
    while i < n:
        if i + 8 > n:
            yield None, None, i  # a timestamp cut short
            return
        (t_us,) = _TS.unpack_from(data, i)
        length = _frame_len(data, i + 8)
        plausible = t_first is None or abs(t_us - t_first) < _RESYNC_WINDOW_US
        if length is not None and plausible and i + 8 + length <= n:
            if t_first is None:
                t_first = t_us
            yield t_us, data[i + 8 : i + 8 + length], i
            i += 8 + length
            continue
        if length is not None and plausible and i + 8 + length > n:
            yield t_us, None, i  # the last frame cut short
            return
        yield None, None, i
        j = i + 1
        while j + 9 <= n:
            (tj,) = _TS.unpack_from(data, j)
            if data[j + 8] in (0xFD, 0xFE) and (
                t_first is None or abs(tj - t_first) < _RESYNC_WINDOW_US
            ):
                break
            j += 1
        else:
            return
        i = j


def dump_tlog(path: Path, types: set[str] | None, limit: int | None) -> DumpResult:
    """Decode a ``.tlog`` with the generated TRMS dialect."""
    from firmware_iface.mavlink import generated

    mav = generated.trms
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    data = path.read_bytes()
    res = DumpResult("tlog")
    t0: int | None = None
    for t_us, frame, offset in iter_tlog(data):
        if frame is None:
            if t_us is not None or offset + 8 > len(data):
                res.truncated_tail = True
                res.notes.append(f"last record at byte {offset} cut short (file truncated)")
            else:
                res.bad += 1
            continue
        try:
            msg = parser.decode(bytearray(frame))
        except Exception:  # pymavlink raises MAVError or struct errors on bad frames
            res.bad += 1
            continue
        name = msg.get_type()
        if name == "BAD_DATA":
            res.bad += 1
            continue
        if name.startswith("UNKNOWN_"):
            res.unknown_ids += 1
            continue
        res.counts[name] += 1
        if types is not None and name not in types:
            continue
        if limit is not None and len(res.messages) >= limit:
            continue
        assert t_us is not None
        t0 = t_us if t0 is None else t0
        fields = {k: _jsonable(getattr(msg, k)) for k in msg.get_fieldnames()}
        units = {k: u for k, u in getattr(msg, "fieldunits_by_name", {}).items() if u}
        entry: dict[str, Any] = {
            "t_unix_s": t_us * 1e-6,
            "t_rel_s": (t_us - t0) * 1e-6,
            "type": name,
            "src_system": msg.get_srcSystem(),
            "src_component": msg.get_srcComponent(),
            "fields": fields,
            "units": units,
        }
        si = _si_of(name, fields)
        if si:
            entry["si"] = si
        res.messages.append(entry)
    return res


def dump_candump(path: Path, types: set[str] | None, limit: int | None) -> DumpResult:
    """Decode a candump ``.log`` with ``trms.dbc`` (physical values, DBC units)."""
    import can

    from firmware_iface.can.codec import load_database

    db = load_database()
    res = DumpResult("candump")
    t0: float | None = None
    try:
        reader = can.CanutilsLogReader(str(path))
        for msg in reader:
            try:
                m = db.get_message_by_frame_id(msg.arbitration_id)
                values = m.decode(bytes(msg.data), decode_choices=False)
            except Exception:  # cantools raises KeyError / DecodeError on unknown or bad frames
                res.bad += 1
                continue
            res.counts[m.name] += 1
            if (types is not None and m.name not in types) or (
                limit is not None and len(res.messages) >= limit
            ):
                continue
            t0 = msg.timestamp if t0 is None else t0
            res.messages.append(
                {
                    "t_unix_s": msg.timestamp,
                    "t_rel_s": msg.timestamp - t0,
                    "type": m.name,
                    "channel": msg.channel,
                    "id": msg.arbitration_id,
                    "fields": {k: _jsonable(v) for k, v in values.items()},
                    "units": {s.name: s.unit for s in m.signals if s.unit},
                }
            )
    except (ValueError, IndexError) as exc:  # python-can's parser on a malformed line
        res.bad += 1
        res.notes.append(f"unreadable line: {' '.join(str(exc).split())}")
    return res


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


def _text_line(e: dict[str, Any]) -> str:
    stamp = time.strftime("%H:%M:%S", time.gmtime(e["t_unix_s"]))
    frac = f"{e['t_unix_s'] % 1:.6f}"[1:]
    who = f"{e['src_system']}/{e['src_component']}" if "src_system" in e else e.get("channel", "")
    units = e.get("units", {})
    fields = " ".join(
        f"{k}={_fmt_value(v)}{(' ' + units[k]) if k in units else ''}" for k, v in e["fields"].items()
    )
    si = e.get("si")
    si_text = (" | " + " ".join(f"{k}={_fmt_value(v)}" for k, v in si.items())) if si else ""
    return f"{e['t_rel_s']:11.6f} {stamp}{frac}Z {who:>6} {e['type']} {fields}{si_text}"


def _dump(args: argparse.Namespace) -> int:
    from trms_hil.core.errors import TrmsError

    path = Path(args.file)
    if not path.exists():
        raise TrmsError(f"{path}: no such file")
    if path.is_dir():
        raise TrmsError(f"{path}: is a directory (give the .tlog or .log file)")
    if args.limit is not None and args.limit < 0:
        raise TrmsError(f"--limit must be >= 0, got {args.limit}")
    types = set(args.type) if args.type else None
    suffix = path.suffix.lower()
    if suffix == ".tlog":
        res = dump_tlog(path, types, args.limit)
    elif suffix in (".log", ".candump"):
        res = dump_candump(path, types, args.limit)
    else:
        raise TrmsError(f"{path}: unknown log type (expected .tlog for MAVLink or .log for candump)")
    total = sum(res.counts.values())
    if total == 0 and (res.bad or res.truncated_tail or path.stat().st_size):
        what = "MAVLink tlog" if res.kind == "tlog" else "candump log of TRMS frames"
        unknown = f", {res.unknown_ids} with unknown ids" if res.unknown_ids else ""
        raise TrmsError(
            f"{path}: nothing decodable ({res.bad} bad records{unknown}): not a {what}?"
        )
    if args.json:
        print(json.dumps(res.to_json(path), allow_nan=False))
        return 0
    for e in res.messages:
        print(_text_line(e))
    summary = ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items()))
    extra = f"; {res.bad} bad record(s) skipped" if res.bad else ""
    if res.unknown_ids:
        extra += f"; {res.unknown_ids} frame(s) with ids outside the dialect skipped"
    print(f"-- {total} message(s): {summary}{extra}", file=sys.stderr)
    for n in res.notes:
        print(f"-- note: {n}", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------- dialect
def dialect_paths() -> dict[str, str]:
    """Where the dialect lives and where pymavlink looks for it."""
    import pymavlink

    from firmware_iface.mavlink import DIALECT_XML, GENERATED_PY

    target = Path(pymavlink.__file__).parent / "dialects" / "v20" / "trms.py"
    return {"xml": str(DIALECT_XML), "module": str(GENERATED_PY), "pymavlink_target": str(target)}


def _dialect(args: argparse.Namespace) -> int:
    import shutil

    from trms_hil.core.errors import TrmsError

    p = dialect_paths()
    target = Path(p["pymavlink_target"])
    src = Path(p["module"])
    installed = target.exists() and target.read_bytes() == src.read_bytes()
    if args.install and not installed:
        try:
            shutil.copyfile(src, target)
        except OSError as exc:
            raise TrmsError(f"cannot write {target}: {exc.strerror}") from None
        installed = True
    command = "MAVLINK20=1 mavlogdump.py --dialect trms FILE.tlog"
    if args.json:
        print(json.dumps({**p, "installed": installed, "mavlogdump": command}))
        return 0
    print(f"TRMS dialect XML      {p['xml']}")
    print(f"generated module      {p['module']}")
    print(f"pymavlink looks in    {target} ({'installed' if installed else 'not installed'})")
    if not installed:
        print("install it with       trms-hil log dialect --install")
    print(f"then                  {command}")
    print("                      (MAVProxy: MAVLINK20=1 mavproxy.py --dialect trms ...)")
    return 0
