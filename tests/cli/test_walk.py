"""Every command of ``trms-hil --help`` with bad input: no traceback, exactly one line on
stderr, the documented exit code (trms_hil/cli/__init__.py: 2 bad input, 3 a rig or link
unreachable: a busy port), and nothing run.

In process (``main([...])``): an uncaught exception fails the test, so a traceback cannot
pass for an error message. The busy port is a real UDP socket bound on 127.0.0.1 for the
test; nothing is sent anywhere.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from trms_hil.cli import COMMANDS, EXIT_BAD_INPUT, EXIT_UNREACHABLE, build_parser, main
from trms_hil.runtime.session import DEFAULT_CONTROLLER

B, U = EXIT_BAD_INPUT, EXIT_UNREACHABLE
A = str(DEFAULT_CONTROLLER)
UDPIN0 = "mavlink:udpin:127.0.0.1:0"

# (argv with {FILE} a plain file, {DIR} an existing directory, {NEW} a path that does not
# exist yet, {RATE} a config with [loop] rate_hz = 200, {BUSY} a bound UDP port; the exit
# code; a piece of the message)
CASES: list[tuple[list[str], int, str]] = [
    ([], B, "required: COMMAND"),
    (["nosuch"], B, "invalid choice: 'nosuch'"),
    # demo
    (["demo", "--link", "inproc", "--out", "{FILE}"], B, "exists and is not a directory"),
    (["demo", "--link", "inproc", "--out", "{FILE}/sub"], B, "Not a directory"),
    (["demo", "--link", "inproc", "--duration", "-1"], B, "--duration: expected a duration in s"),
    (["demo", "--link", "inproc", "--duration", "nan"], B, "--duration: expected a duration in s"),
    (["demo", "--link", "inproc", "--duration", "0"], B, "--duration: expected a duration in s"),
    (["demo", "--link", "bogus"], B, "invalid choice: 'bogus'"),
    (["demo", "--link", "inproc", "--config", "{RATE}", "--out", "{NEW}"], B,
     "[loop] rate_hz = 200 Hz, but the demo runs at its scenario's rate"),
    (["demo", "--link", "inproc", "--gcs", "mavlink:bogus", "--out", "{NEW}"], B, "link URL"),
    (["demo", "--link", "inproc", "--gcs", "mavlink:udpin:127.0.0.1:{BUSY}", "--out", "{NEW}"],
     U, "cannot bind (Address already in use)"),
    (["demo", "--link", "inproc", "--scenario", "nosuch"], B, "unknown scenario 'nosuch'"),
    (["demo", "--link", "inproc", "--controller", "{FILE}"], B, "not valid JSON"),
    (["demo", "--link", "inproc", "--fault", "bogus"], B, "unknown kind 'bogus'"),
    (["demo", "--link", "inproc", "--realtime", "--out", "{NEW}"], B, "lockstep only"),
    # serve
    (["serve", "--link", UDPIN0, "--controller", A, "--duration", "-1"], B, "--duration"),
    (["serve", "--link", UDPIN0, "--controller", A, "--duration", "nan"], B, "--duration"),
    (["serve", "--link", "mavlink:bogus", "--controller", A, "--gcs", "", "--out", "{NEW}"], B,
     "link URL 'mavlink:bogus'"),
    (["serve", "--link", "bogus:x", "--controller", A, "--gcs", "", "--out", "{NEW}"], B,
     "unknown link 'bogus:x'"),
    (["serve", "--link", "mavlink:udpin:127.0.0.1:{BUSY}", "--controller", A, "--gcs", "",
      "--out", "{NEW}"], U, "cannot bind (Address already in use)"),
    (["serve", "--link", UDPIN0, "--controller", A, "--gcs", "mavlink:udpin:127.0.0.1:{BUSY}",
      "--out", "{NEW}"], U, "cannot bind (Address already in use)"),
    (["serve", "--link", UDPIN0, "--controller", A, "--gcs", "mavlink:bogus", "--out", "{NEW}"],
     B, "link URL 'mavlink:bogus'"),
    (["serve", "--link", "can:bogus:x", "--controller", A, "--gcs", "", "--out", "{NEW}"], B,
     "CAN interface 'bogus' unknown to python-can"),
    (["serve", "--link", UDPIN0, "--controller", "/nonexistent.json"], B, "not found"),
    (["serve", "--link", UDPIN0, "--controller", A, "--out", "{FILE}"], B,
     "exists and is not a directory"),
    (["serve"], B, "required: --link, --controller"),
    # sim
    (["sim", "--link", "mavlink:bogus"], B, "link URL 'mavlink:bogus'"),
    (["sim", "--link", "mavlink:udpin:127.0.0.1:99999"], B, "port 99999 not in 0..65535"),
    (["sim", "--link", "can:bogus:x"], B, "CAN interface 'bogus' unknown to python-can"),
    (["sim", "--link", "mavlink:udpin:127.0.0.1:{BUSY}"], U, "cannot bind (Address already in use)"),
    (["sim", "--link", "mavlink:udpout:127.0.0.1:9", "--duration", "-1"], B, "duration_s"),
    (["sim", "--link", "mavlink:udpout:127.0.0.1:9", "--fault", "bogus"], B, "unknown kind"),
    (["sim", "--link", "mavlink:udpout:127.0.0.1:9", "--config", "/nonexistent.toml"], B,
     "not found"),
    # design, campaign, analyze, compare
    (["design", "--spec", "/nonexistent.toml", "--out", "{NEW}"], B, "not found"),
    (["design", "--spec", "{FILE}", "--out", "{NEW}"], B, "not valid TOML"),
    (["campaign", "--controller", A, "--plants", "-1"], B, "--plants must be >= 0"),
    (["campaign", "--controller", "/nonexistent.json"], B, "not found"),
    (["campaign", "--controller", A, "--plants", "1", "--corners", "0", "--out", "{FILE}"], B,
     "exists and is not a directory"),
    (["analyze", "--out", "{FILE}"], B, "exists and is not a directory"),
    (["analyze", "--out", "{FILE}/sub"], B, "is not a directory"),
    (["analyze", "--controller", "/nonexistent.json"], B, "not found"),
    (["analyze", "--delay-s", "nan"], B, "--delay-s"),
    (["compare", "--out", "{FILE}"], B, "exists and is not a directory"),
    (["compare", "--link", "bogus"], B, "invalid choice: 'bogus'"),
    (["compare", "--scenario", "nosuch"], B, "unknown scenario 'nosuch'"),
    # metrics, export
    (["metrics", "/nonexistent"], B, "no such run directory or file"),
    (["metrics", "{FILE}"], B, "missing column"),
    (["metrics", "{FILE}", "--time-unit", "hours"], B, "invalid choice: 'hours'"),
    (["export", "/nonexistent", "--csv", "{NEW}"], B, "no such run directory"),
    (["export", "{DIR}", "--csv", "{NEW}"], B, "no telemetry.arrows"),
    # model
    (["model"], B, "required: ACTION"),
    (["model", "params", "--out", "{DIR}"], B, "is a directory (give a file name)"),
    (["model", "params", "--out", "{NEW}/x.toml"], B, "does not exist"),
    (["model", "simulate", "--input", "{CSV}", "--out", "{NEW}", "--dt", "0"], B, "--dt"),
    (["model", "simulate", "--input", "{CSV}", "--out", "{NEW}", "--dt", "-1"], B, "--dt"),
    (["model", "simulate", "--input", "{CSV}", "--out", "{NEW}", "--dt", "nan"], B, "--dt"),
    (["model", "simulate", "--input", "{CSV}", "--out", "{DIR}"], B, "is a directory"),
    (["model", "simulate", "--input", "/nonexistent.csv", "--out", "{NEW}"], B, "not found"),
    (["model", "linearize", "--at", "x"], B, "--at expects THETA,PHI"),
    (["model", "linearize", "--params", "{FILE}"], B, "not valid TOML"),
    # doctor, log
    (["doctor", "--rate", "-5"], B, "--rate must be in"),
    (["doctor", "--rate", "abc"], B, "invalid float value: 'abc'"),
    (["doctor", "--duration", "nan"], B, "--duration must be in"),
    (["log"], B, "required: SUBCOMMAND"),
    (["log", "dump", "/nonexistent.tlog"], B, "no such file"),
    (["log", "dump", "{DIR}"], B, "is a directory"),
    (["log", "dump", "{FILE}"], B, "unknown log type"),
    (["log", "dump", "{FILE}.tlog", "--limit", "-1"], B, "--limit must be >= 0"),
]


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    root = tmp_path_factory.mktemp("walk")
    plain = root / "plain.txt"
    plain.write_text("x\n")
    (root / "plain.txt.tlog").write_bytes(b"")
    (root / "adir").mkdir()
    rate = root / "rate.toml"
    rate.write_text("[loop]\nrate_hz = 200\n")
    csv = root / "in.csv"
    csv.write_text("t,u1,u2\n0,0,0\n0.1,1,1\n")
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    yield {"FILE": str(plain), "DIR": str(root / "adir"), "RATE": str(rate), "CSV": str(csv),
           "BUSY": str(busy.getsockname()[1]), "ROOT": root}  # fmt: skip
    busy.close()


def _run(capsys, argv: list[str]) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse: its own one-line error (trms_hil.cli.Parser)
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def test_every_command_is_walked():
    """The walk covers every command the parser offers (and log/model's sub-commands)."""
    offered = {name for name, _, _ in COMMANDS}
    walked = {argv[0] for argv, _, _ in CASES if argv}
    assert offered <= walked, offered - walked
    assert "dump" in {a[1] for a, _, _ in CASES if a[:1] == ["log"] and len(a) > 1}
    sub = {a[1] for a, _, _ in CASES if a[:1] == ["model"] and len(a) > 1}
    assert sub == {"params", "simulate", "linearize"}
    build_parser()  # every command module imports


@pytest.mark.parametrize(("argv", "code", "expected"), CASES,
                         ids=[" ".join(a) or "(none)" for a, _, _ in CASES])  # fmt: skip
def test_bad_input_is_one_line_and_its_exit_code(capsys, places, monkeypatch, argv, code, expected):
    root: Path = places["ROOT"]
    monkeypatch.chdir(root)  # default run directories (runs/...) land in the test's tmp dir
    new = root / f"new-{abs(hash(tuple(argv)))}"
    subst = {**places, "NEW": str(new)}
    args = [a.format(**subst) for a in argv]
    got, err = _run(capsys, args)
    assert got == code, err
    assert err.count("\n") == 1 and err.endswith("\n"), err  # exactly one line
    assert "error: " in err and "Traceback" not in err, err
    assert expected in err, err
    assert not (root / "runs").exists(), "a run started"
