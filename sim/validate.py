"""The one validation layer: field specs for frozen dataclasses, and file readers with limits.

Every configuration the project reads (service config, rig config, scenario, design spec,
controller artifact, plant parameters) goes through here:

- **Readers** (:func:`read_toml`, :func:`read_json`) read at most ``MAX_FILE_BYTES``,
  refuse nesting deeper than ``MAX_DEPTH`` and numbers the parser cannot take (a
  5000-digit integer), and turn every failure into one line: a :class:`ConfigError`
  (exit code 2 on the command line), never a traceback.
- **Field specs** (:func:`number`, :func:`integer`, :func:`flag`, :func:`text`,
  :func:`integers`) are ``dataclasses.field`` objects that carry the unit,
  the bounds, the default and a one-line doc. :func:`from_table` builds a frozen dataclass
  from a parsed table (unknown keys, wrong types, non-finite numbers and out-of-range
  values refused, naming the field); :func:`check_fields` validates an instance built in
  code (call it from ``__post_init__``), so a dataclass cannot hold a value its file
  could not.

The same bounds serve the ground station (its PARAM table reads them from the specs) and
follow the wire (e.g. a voltage limit never exceeds what the actuator frame can carry).
This module lives in :mod:`sim` so that every package can use it (``sim`` never imports
``trms_hil``; ``firmware_iface`` needs none of it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from sim.errors import ConfigError

__all__ = [
    "MAX_DEPTH",
    "MAX_FILE_BYTES",
    "FieldSpec",
    "check_depth",
    "check_fields",
    "field_table",
    "flag",
    "from_table",
    "integer",
    "integers",
    "number",
    "read_json",
    "read_text",
    "read_toml",
    "spec_of",
    "text",
]

#: Largest configuration file read (bytes). The shipped controller artifacts are ~100 KB.
MAX_FILE_BYTES = 4 << 20
#: Deepest nesting of tables/arrays/objects accepted.
MAX_DEPTH = 32
#: Largest integer magnitude accepted in a field (seeds, ids, counts).
MAX_INT = 2**63 - 1

SPEC = "trms.spec"
T = TypeVar("T")


# ------------------------------------------------------------------ readers
def read_text(
    path: str | os.PathLike[str],
    what: str = "file",
    error: type[ConfigError] = ConfigError,
    max_bytes: int = MAX_FILE_BYTES,
) -> str:
    """Read a UTF-8 text file with a size bound.

    Raises
    ------
    ConfigError
        Missing, unreadable, not a regular file, larger than ``max_bytes`` or not UTF-8.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO must not block
    except FileNotFoundError:
        raise error(f"{what} not found: {p} (cannot read it)") from None
    except OSError as exc:
        raise error(f"{p}: cannot read {what} ({exc.strerror})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise error(f"{p}: cannot read {what} (not a regular file)")
        chunks = []
        left = max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        data = b"".join(chunks)
    except OSError as exc:
        raise error(f"{p}: cannot read {what} ({exc.strerror})") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise error(f"{p}: {what} larger than {max_bytes} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{p}: cannot read {what} (not UTF-8 text)") from None


def check_depth(value: Any, where: str, max_depth: int = MAX_DEPTH,
                error: type[ConfigError] = ConfigError) -> None:  # fmt: skip
    """Refuse containers nested deeper than ``max_depth`` (iterative: no recursion)."""
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict | list):
            if d >= max_depth:
                raise error(f"{where}: nested deeper than {max_depth} levels")
            items = v.values() if isinstance(v, dict) else v
            stack.extend((x, d + 1) for x in items if isinstance(x, dict | list))


def _parse(text: str, parse: Callable[[str], Any], p: Path, what: str,
           error: type[ConfigError], syntax: type[Exception], kind: str) -> Any:  # fmt: skip
    try:
        data = parse(text)
    except syntax as exc:
        msg = " ".join(str(exc).split())
        raise error(f"{p}: not valid {kind} ({kind} syntax error: {msg})") from None
    except RecursionError:
        raise error(f"{p}: {what} nested deeper than {MAX_DEPTH} levels") from None
    except (ValueError, OverflowError) as exc:  # e.g. an integer of thousands of digits
        msg = " ".join(str(exc).split())[:120]
        raise error(f"{p}: {what} has a value the parser refuses ({msg})") from None
    check_depth(data, str(p), MAX_DEPTH, error)
    return data


def read_toml(
    path: str | os.PathLike[str], what: str = "file", error: type[ConfigError] = ConfigError
) -> dict[str, Any]:
    """Parse ``path`` as TOML, with the size, depth and number limits of this module.

    Raises
    ------
    ConfigError
        One line: missing or unreadable file, too large, not TOML, too deep.
    """
    p = Path(path)
    data = _parse(read_text(p, what, error), tomllib.loads, p, what, error,
                  tomllib.TOMLDecodeError, "TOML")  # fmt: skip
    return dict(data)


def read_json(
    path: str | os.PathLike[str],
    what: str = "file",
    error: type[ConfigError] = ConfigError,
    max_bytes: int = MAX_FILE_BYTES,
) -> Any:
    """Parse ``path`` as JSON, with the limits of this module (NaN and ±Infinity parse;
    the field specs refuse them with the field's name).

    Raises
    ------
    ConfigError
        One line: missing or unreadable file, too large, not JSON, too deep.
    """
    p = Path(path)
    return _parse(read_text(p, what, error, max_bytes), json.loads, p, what, error,
                  json.JSONDecodeError, "JSON")  # fmt: skip


# ------------------------------------------------------------------ field specs
@dataclass(frozen=True)
class FieldSpec:
    """What one configuration field may hold.

    Attributes
    ----------
    kind : str
        ``float``, ``int``, ``bool``, ``str`` or ``ints`` (a list of integers). A nested
        section is a field whose ``default_factory`` is a dataclass with specs.
    unit : str
        SI unit ("s", "Hz", "rad", "rad/s", "V", "1" for counts and codes).
    lo, hi : float or None
        Bounds (inclusive unless ``lo_open``/``hi_open``).
    choices : tuple of str or None
        Allowed strings.
    optional : bool
        The default is None and the key may be absent.
    max_len : int
        Longest string or list.
    doc : str
        One line.
    """

    kind: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] | None = None
    optional: bool = False
    max_len: int = 4096
    doc: str = ""

    def bounds_text(self) -> str:
        """The range as text, e.g. ``(0, 8.191]``."""
        if self.choices is not None:
            return ", ".join(self.choices)
        if self.lo is None and self.hi is None:
            return ""
        left = "(" if self.lo_open else "["
        right = ")" if self.hi_open else "]"
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{left}{lo}, {hi}{right}"

    def range_error(self, where: str, shown: str) -> ConfigError:
        """The one-line error for a value outside the bounds."""
        unit = f" {self.unit}" if self.unit not in ("", "1") else ""
        if self.lo is not None and self.hi is not None:
            need = f"in {self.bounds_text()}{unit}"
        elif self.lo is not None:
            need = f"{'>' if self.lo_open else '>='} {self.lo:g}{unit}"
        else:
            need = f"{'<' if self.hi_open else '<='} {self.hi:g}{unit}"
        return ConfigError(f"{where}: must be {need}, got {shown}")

    def _in_range(self, v: float) -> bool:
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        return not (self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi))

    def check(self, value: Any, where: str) -> Any:
        """``value`` converted to the field's type, or a one-line :class:`ConfigError`."""
        if value is None and self.optional:
            return None
        k = self.kind
        if k == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{where}: expected true or false, got {_show(value)}")
            return value
        if k == "str":
            if not isinstance(value, str):
                raise ConfigError(f"{where}: expected a string, got {_show(value)}")
            if len(value) > self.max_len:
                raise ConfigError(f"{where}: longer than {self.max_len} characters")
            if self.choices is not None and value not in self.choices:
                raise ConfigError(f"{where}: must be one of {', '.join(self.choices)}; got {value!r}")
            return value
        if k == "ints":
            if not isinstance(value, list | tuple):
                raise ConfigError(f"{where}: expected a list of integers, got {_show(value)}")
            if not value or len(value) > self.max_len:
                raise ConfigError(f"{where}: expected 1..{self.max_len} integers")
            return tuple(self._integer(v, f"{where}[{i}]") for i, v in enumerate(value))
        if k == "int":
            return self._integer(value, where)
        if k == "float":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{where}: expected a number, got {_show(value)}")
            try:
                v = float(value)
            except OverflowError:
                raise ConfigError(f"{where}: {_show(value)} is too large") from None
            if not math.isfinite(v):
                raise ConfigError(f"{where}: not a finite number ({v!r})")
            if not self._in_range(v):
                raise self.range_error(where, f"{v:g}")
            return v
        raise TypeError(f"unknown field kind {k!r}")  # pragma: no cover - programming error

    def _integer(self, value: Any, where: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_show(value)}")
        if not -MAX_INT - 1 <= value <= MAX_INT:
            raise ConfigError(f"{where}: integer too large")
        if not self._in_range(value):
            raise self.range_error(where, str(value))
        return int(value)


def _show(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _field(default: Any, spec: FieldSpec) -> Any:
    if isinstance(default, list | dict | set):
        raise TypeError("mutable defaults are not allowed; use a tuple")
    return dataclasses.field(default=default, metadata={SPEC: spec})


def number(default: float | None, *, unit: str, lo: float | None = None,
           hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
           optional: bool = False, doc: str = "") -> Any:  # fmt: skip
    """A finite float field with a unit and bounds (``optional``: default None)."""
    return _field(default, FieldSpec("float", unit, lo, hi, lo_open, hi_open,
                                     optional=optional, doc=doc))  # fmt: skip


def integer(default: int | None, *, lo: int, hi: int, unit: str = "1", optional: bool = False,
            doc: str = "") -> Any:  # fmt: skip
    """An integer field with bounds (``optional``: default None, may be absent)."""
    return _field(default, FieldSpec("int", unit, lo, hi, optional=optional, doc=doc))


def flag(default: bool, *, doc: str = "") -> Any:
    """A boolean field."""
    return _field(default, FieldSpec("bool", doc=doc))


def text(default: str | None, *, choices: tuple[str, ...] | None = None, max_len: int = 4096,
         optional: bool = False, doc: str = "") -> Any:  # fmt: skip
    """A string field (``choices``: one of them)."""
    return _field(default, FieldSpec("str", choices=choices, max_len=max_len,
                                     optional=optional, doc=doc))  # fmt: skip


def integers(default: tuple[int, ...], *, lo: int, hi: int, max_len: int = 64,
             doc: str = "") -> Any:  # fmt: skip
    """A non-empty tuple of integers, each in ``[lo, hi]`` (a TOML array)."""
    return _field(default, FieldSpec("ints", "1", lo, hi, max_len=max_len, doc=doc))


def spec_of(cls: Any, name: str) -> FieldSpec:
    """The :class:`FieldSpec` of field ``name`` of dataclass ``cls``."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            spec = f.metadata.get(SPEC)
            if spec is None:
                raise KeyError(f"{cls.__name__}.{name} has no field spec")
            return spec  # type: ignore[no-any-return]
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def check_fields(obj: Any, where: str = "") -> None:
    """Validate every spec'd field of a dataclass instance in place (``__post_init__``).

    Values are normalised (an int given for a float field becomes a float).

    Raises
    ------
    ConfigError
        One line naming ``where.field``.
    """
    prefix = f"{where}." if where else ""
    for f in dataclasses.fields(obj):
        spec = f.metadata.get(SPEC)
        if spec is None:
            continue
        value = getattr(obj, f.name)
        checked = spec.check(value, f"{prefix}{f.name}")
        if checked is not value:
            object.__setattr__(obj, f.name, checked)


def from_table(cls: type[T], data: Any, where: str,
               convert: Mapping[str, Callable[[Any], Any]] | None = None) -> T:  # fmt: skip
    """Build dataclass ``cls`` from a parsed table (a TOML table or a JSON object).

    Keys must be fields of ``cls``; absent keys take the default; nested sections are
    built recursively. ``convert`` maps a field name to a function applied after the
    check (e.g. to resolve a relative path).

    Raises
    ------
    ConfigError
        Not a table, unknown key, wrong type, out of range (one line naming the field).
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {_show(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        f = fields.get(key)
        if f is None:
            raise ConfigError(f"{where}: unknown field {key!r}")
        name = f"{where}.{key}"
        factory = f.default_factory
        if dataclasses.is_dataclass(factory) and isinstance(factory, type):  # a section
            kwargs[key] = from_table(factory, value, name)
            continue
        spec = f.metadata.get(SPEC)
        if spec is None:
            raise ConfigError(f"{where}: unknown field {key!r}")
        v = spec.check(value, name)
        if convert and key in convert:
            v = convert[key](v)
        kwargs[key] = v
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def field_table(cls: Any) -> str:
    """The fields of ``cls`` as a Markdown table (key, unit, default, range, meaning)."""
    lines = ["| key | unit | default | range | meaning |", "|---|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(SPEC)
        if spec is None:
            continue
        default = f.default
        if isinstance(default, bool):
            shown = "true" if default else "false"
        elif isinstance(default, str):
            shown = f'"{default}"'
        elif isinstance(default, tuple):
            shown = "[" + ", ".join(str(v) for v in default) + "]"
        else:
            shown = "" if default is None else f"{default:g}" if isinstance(default, float) else str(default)
        cells = (f"`{f.name}`", spec.unit, shown, spec.bounds_text(), spec.doc)
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"
