"""Bad input to export, compare, metrics, doctor and log: one line on stderr, exit 2,
no traceback, nothing started (in process: an uncaught exception fails the test)."""

from __future__ import annotations

from pathlib import Path

import pytest

from trms_hil.cli import main


@pytest.fixture()
def a_file(tmp_path: Path) -> Path:
    p = tmp_path / "plain.txt"
    p.write_text("not a directory\n")
    return p


def _one_line_exit_2(capsys, argv: list[str], expected: str) -> None:
    assert main(argv) == 2
    cap = capsys.readouterr()
    assert expected in cap.err, cap.err
    assert cap.err.count("\n") == 1 and cap.err.startswith("trms-hil: error: ")


def test_compare_out_is_a_file(capsys, a_file: Path):
    _one_line_exit_2(capsys, ["compare", "--out", str(a_file), "--no-plots"],
                     f"--out {a_file}: exists and is not a directory")  # fmt: skip
    _one_line_exit_2(capsys, ["compare", "--out", str(a_file / "sub")],
                     f"--out {a_file / 'sub'}: {a_file} is not a directory")  # fmt: skip


def test_export_targets(capsys, scenario_dir: Path, a_file: Path, tmp_path: Path):
    _one_line_exit_2(capsys, ["export", str(scenario_dir), "--csv", str(tmp_path)],
                     "is a directory (give a file name)")  # fmt: skip
    _one_line_exit_2(capsys, ["export", str(scenario_dir), "--parquet",
                              str(tmp_path / "nodir" / "x.parquet")], "does not exist")  # fmt: skip
    _one_line_exit_2(capsys, ["export", str(scenario_dir), "--csv", str(a_file / "x.csv")],
                     f"{a_file} is not a directory")  # fmt: skip
    empty = tmp_path / "empty" / "telemetry.arrows"
    empty.parent.mkdir()
    empty.write_bytes(b"")
    _one_line_exit_2(capsys, ["export", str(empty.parent), "--csv", str(tmp_path / "o.csv")],
                     "no rows to export")  # fmt: skip


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["metrics", "/nonexistent/run"], "no such run directory or file"),
        (["log", "dump", "/nonexistent.tlog"], "no such file"),
        (["log", "dump", "/"], "is a directory"),
        (["doctor", "--rate", "-5"], "--rate must be in"),
    ],
)
def test_walk(capsys, argv, expected):
    _one_line_exit_2(capsys, argv, expected)
