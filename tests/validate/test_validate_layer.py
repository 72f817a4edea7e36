"""Unit tests of the one validation layer itself (sim/validate.py): the readers' limits and
the field specs' checks, each failure one line naming the field."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from sim.errors import ConfigError
from sim.validate import (
    MAX_DEPTH,
    MAX_INT,
    FieldSpec,
    check_depth,
    check_fields,
    field_table,
    flag,
    from_table,
    integer,
    integers,
    number,
    read_json,
    read_text,
    read_toml,
    spec_of,
    text,
)


def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


# ------------------------------------------------------------------ readers
def test_read_text_bounds_the_size_and_wants_a_regular_utf8_file(tmp_path):
    p = tmp_path / "a.toml"
    p.write_bytes(b"x" * 100)
    assert read_text(p, max_bytes=100) == "x" * 100
    with pytest.raises(ConfigError, match="larger than 99 bytes") as e:
        read_text(p, "config file", max_bytes=99)
    one_line(e)
    p.write_bytes(b"\xff\xfe")
    with pytest.raises(ConfigError, match="not UTF-8"):
        read_text(p)
    with pytest.raises(ConfigError, match="not found"):
        read_text(tmp_path / "missing")
    with pytest.raises(ConfigError, match="not a regular file"):
        read_text(tmp_path)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)  # opened without blocking, refused without reading
    with pytest.raises(ConfigError, match="not a regular file"):
        read_text(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):
        read_text("/dev/zero")  # never read without bound


def test_read_toml_and_json_refuse_depth_syntax_and_huge_numbers(tmp_path):
    p = tmp_path / "a.toml"
    p.write_text("a = " + "[" * (MAX_DEPTH + 1) + "]" * (MAX_DEPTH + 1))
    with pytest.raises(ConfigError, match=f"nested deeper than {MAX_DEPTH}") as e:
        read_toml(p)
    one_line(e)
    p.write_text("a = " + "[" * (MAX_DEPTH - 1) + "]" * (MAX_DEPTH - 1))
    assert read_toml(p)["a"] is not None  # 32 levels (the table is one) are fine
    p.write_text("a = \n= 1")
    with pytest.raises(ConfigError, match="not valid TOML") as e:
        read_toml(p)
    one_line(e)
    j = tmp_path / "a.json"
    j.write_text("[" * 20000 + "]" * 20000)
    with pytest.raises(ConfigError, match="nested deeper") as e:
        read_json(j)
    one_line(e)
    j.write_text('{"n": ' + "9" * 5000 + "}")
    with pytest.raises(ConfigError, match="refuses") as e:
        read_json(j)
    one_line(e)
    j.write_text('{"x": NaN, "y": -Infinity}')  # parsed: the field specs refuse them
    v = read_json(j)
    assert math.isnan(v["x"]) and v["y"] == -math.inf
    j.write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        read_json(j)


def test_check_depth_is_iterative():
    deep: list = []
    cur = deep
    for _ in range(100_000):  # far beyond the recursion limit
        nxt: list = []
        cur.append(nxt)
        cur = nxt
    with pytest.raises(ConfigError, match="nested deeper than 32"):
        check_depth(deep, "x")
    check_depth({"a": [[1]]}, "x", max_depth=3)
    with pytest.raises(ConfigError):
        check_depth({"a": [[1]]}, "x", max_depth=2)


# ------------------------------------------------------------------ field specs
@pytest.mark.parametrize(("spec", "value", "expect"), [
    (FieldSpec("float", "s", 0.0, 1.0), 1, 1.0),  # an int for a float: normalised
    (FieldSpec("float", "s", 0.0, 1.0), 0.0, 0.0),
    (FieldSpec("int", "1", 1, 5), 5, 5),
    (FieldSpec("bool"), False, False),
    (FieldSpec("str", choices=("a", "b")), "b", "b"),
    (FieldSpec("ints", "1", 1, 255), [1, 255], (1, 255)),
    (FieldSpec("float", "s", 0.0, 1.0, optional=True), None, None),
])  # fmt: skip
def test_a_spec_takes_what_it_allows(spec, value, expect):
    got = spec.check(value, "t.x")
    assert got == expect and type(got) is type(expect)


@pytest.mark.parametrize(("spec", "value", "match"), [
    (FieldSpec("float", "s", 0.0, 1.0), math.nan, "not a finite number"),
    (FieldSpec("float", "s", 0.0, 1.0), math.inf, "not a finite number"),
    (FieldSpec("float", "s", 0.0, 1.0), 10**400, "too large"),
    (FieldSpec("float", "s", 0.0, 1.0), 1.5, r"must be in \[0, 1\] s, got 1.5"),
    (FieldSpec("float", "V", 0.0, 8.191, lo_open=True), 0.0, r"must be in \(0, 8.191\] V"),
    (FieldSpec("float", "V", 0.0, 1.0, hi_open=True), 1.0, r"must be in \[0, 1\)"),
    (FieldSpec("float", "s", 0.0, None), -1.0, "must be >= 0 s"),
    (FieldSpec("float", "s", None, 2.0, hi_open=True), 2.0, "must be < 2 s"),
    (FieldSpec("float", "s", 0.0, 1.0), True, "expected a number"),
    (FieldSpec("float", "s", 0.0, 1.0), "1", "expected a number"),
    (FieldSpec("int", "1", 1, 5), 6, r"must be in \[1, 5\], got 6"),
    (FieldSpec("int", "1", 1, 5), 2.0, "expected an integer"),
    (FieldSpec("int", "1", 1, 5), True, "expected an integer"),
    (FieldSpec("int", "1", None, None), MAX_INT + 1, "integer too large"),
    (FieldSpec("bool"), 1, "expected true or false"),
    (FieldSpec("str", choices=("a", "b")), "c", "must be one of a, b"),
    (FieldSpec("str", max_len=3), "abcd", "longer than 3"),
    (FieldSpec("str"), 3, "expected a string"),
    (FieldSpec("ints", "1", 1, 255), [], "expected 1..4096 integers"),
    (FieldSpec("ints", "1", 1, 255), [1, 256], r"t.x\[1\]: must be in \[1, 255\]"),
    (FieldSpec("ints", "1", 1, 255), 255, "expected a list of integers"),
    (FieldSpec("float", "s", 0.0, 1.0), None, "expected a number"),  # not optional
])  # fmt: skip
def test_a_spec_refuses_with_one_line_naming_the_field(spec, value, match):
    with pytest.raises(ConfigError, match=match) as e:
        spec.check(value, "t.x")
    assert one_line(e).startswith("t.x")


def test_bounds_text():
    assert FieldSpec("float", lo=0.0, hi=8.191, lo_open=True).bounds_text() == "(0, 8.191]"
    assert FieldSpec("float", lo=1.0, hi=None).bounds_text() == "[1, inf]"
    assert FieldSpec("str", choices=("on", "off")).bounds_text() == "on, off"
    assert FieldSpec("float").bounds_text() == ""


@dataclass(frozen=True)
class Inner:
    gain: float = number(1.0, unit="1", lo=0.0, hi=2.0, doc="a gain")


@dataclass(frozen=True)
class Outer:
    rate_hz: float = number(100.0, unit="Hz", lo=1.0, hi=1000.0, doc="a rate")
    n: int = integer(3, lo=1, hi=10, doc="a count")
    on: bool = flag(True, doc="a flag")
    mode: str = text("a", choices=("a", "b"), doc="a mode")
    ids: tuple[int, ...] = integers((255,), lo=1, hi=255, doc="ids")
    path: str | None = text(None, optional=True, doc="a path")
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        check_fields(self, "outer")


def test_from_table_builds_checks_and_names_the_field():
    o = from_table(Outer, {"rate_hz": 50, "inner": {"gain": 0.5}, "ids": [1, 2]}, "f")
    assert o == Outer(rate_hz=50.0, inner=Inner(0.5), ids=(1, 2))
    assert type(o.rate_hz) is float
    assert from_table(Outer, None, "f") == Outer()
    assert from_table(Outer, {"path": "x"}, "f", convert={"path": lambda v: "/abs/" + v}).path == "/abs/x"
    for data, match in [
        ({"nope": 1}, "f: unknown field 'nope'"),
        ({"inner": {"gain": 3.0}}, r"f.inner.gain: must be in \[0, 2\]"),
        ({"inner": 1}, "f.inner: expected a table"),
        ({"rate_hz": math.nan}, "f.rate_hz: not a finite number"),
        ({"ids": [0]}, r"f.ids\[0\]"),
    ]:
        with pytest.raises(ConfigError, match=match) as e:
            from_table(Outer, data, "f")
        one_line(e)
    with pytest.raises(ConfigError, match="expected a table"):
        from_table(Outer, [1], "f")


def test_check_fields_holds_a_dataclass_built_in_code_to_its_file_bounds():
    with pytest.raises(ConfigError, match=r"outer.n: must be in \[1, 10\]"):
        Outer(n=11)
    with pytest.raises(ConfigError, match=r"outer\.rate_hz: not a finite"):
        Outer(rate_hz=math.inf)
    assert type(Outer(rate_hz=10).rate_hz) is float  # normalised in place


def test_specs_refuse_mutable_defaults_and_spec_of_finds_them():
    with pytest.raises(TypeError, match="mutable defaults"):
        number([1.0], unit="s")  # type: ignore[arg-type]
    assert spec_of(Outer, "n") == FieldSpec("int", "1", 1, 10, doc="a count")
    with pytest.raises(KeyError):
        spec_of(Outer, "inner")  # a section, no spec
    with pytest.raises(KeyError):
        spec_of(Outer, "missing")


def test_field_table_lists_every_spec_d_field():
    table = field_table(Outer).splitlines()
    assert table[0] == "| key | unit | default | range | meaning |"
    rows = {r.split("|")[1].strip(): r for r in table[2:]}
    assert set(rows) == {f"`{f.name}`" for f in dataclasses.fields(Outer) if f.name != "inner"}
    assert rows["`rate_hz`"] == "| `rate_hz` | Hz | 100 | [1, 1000] | a rate |"
    assert rows["`ids`"] == "| `ids` | 1 | [255] | [1, 255] | ids |"
    assert rows["`on`"].split("|")[3].strip() == "true"
    assert rows["`mode`"].split("|")[3].strip() == '"a"'


def test_a_real_file_end_to_end(tmp_path: Path):
    p = tmp_path / "o.toml"
    p.write_text("rate_hz = 2e3\n")
    with pytest.raises(ConfigError, match=r"o: must|rate_hz: must be in \[1, 1000\] Hz, got 2000"):
        from_table(Outer, read_toml(p), "o")
