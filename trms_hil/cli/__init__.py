"""Command-line entry point ``trms-hil``: argument parsing and wiring only.

Each sub-command lives in its own module of this package and provides two functions::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

Command modules keep their heavy imports inside ``run`` so that ``trms-hil --help`` and
every ``--help`` stay fast. A command whose module is not installed is not offered.

Every command reports a user error as one line on stderr, ``trms-hil: error: ...`` (or
``trms-hil CMD: error: ...`` for a malformed command line), never a traceback, and exits
with the same codes:

==  =====================================================================================
0   done
1   the run ended in FAILSAFE (``demo``), or the check found a problem (``doctor``)
2   bad input: a malformed command line, URL, configuration, artifact or data file, an
    output path that cannot be written
3   the rig or a link is unreachable: an address or port that cannot be bound (busy), no
    sensor frame within the start-up timeout, the link failed while running
4   the run finished but its telemetry is incomplete (write errors)
130 interrupted (SIGINT before the run started)
==  =====================================================================================
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import math
import sys
from collections.abc import Sequence
from typing import NoReturn

#: Exit codes of every command (see the module docstring).
EXIT_OK, EXIT_FAILSAFE, EXIT_BAD_INPUT, EXIT_UNREACHABLE, EXIT_TELEMETRY = 0, 1, 2, 3, 4

# (command, module, one-line help)
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("demo", "demo", "simulated rig + service + default controller; Table 5 at the end"),
    ("serve", "serve", "run the HIL service against a rig"),
    ("sim", "sim", "run the virtual rig alone on a link"),
    ("design", "design", "MOI design of an H-infinity controller from a spec"),
    ("campaign", "campaign", "controllers over plants of the parameter box, corners included"),
    ("analyze", "analyze", "gamma, margins and plots of a controller artifact"),
    ("metrics", "metrics", "Table 5 metrics of a run directory or CSV"),
    ("export", "export", "export a run archive to CSV or Parquet"),
    ("compare", "compare", "all controllers on one scenario, one table"),
    ("model", "model", "the plant model: linearize, simulate"),
    ("doctor", "doctor", "check this machine for real-time runs: latency, ports, viewer"),
    ("log", "log", "raw traffic logs: decode a .tlog or candump .log"),
)


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit 2): the usage is in
    ``--help``, not repeated above every mistake."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {' '.join(message.split())} "
                  f"(see {self.prog} --help)\n")  # fmt: skip


def seconds(text: str) -> float:
    """argparse type of a duration in seconds: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a duration in s (a finite number > 0), got {text!r}")
    return value


def _user_error_types() -> tuple[type[BaseException], ...]:
    from sim.errors import ConfigError
    from trms_hil.core.errors import TrmsError

    types: list[type[BaseException]] = [TrmsError, ConfigError]
    try:
        from firmware_iface.errors import WireError
    except ImportError:  # pragma: no cover - firmware_iface always ships
        pass
    else:
        types.append(WireError)
    return tuple(types)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every installed sub-command."""
    from trms_hil import __version__

    parser = Parser(
        prog="trms-hil",
        description="Hardware-in-the-loop service for the twin rotor MIMO system (TRMS).",
    )
    parser.add_argument("--version", action="version", version=f"trms-hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name, help_text in COMMANDS:
        full = f"{__name__}.{module_name}"
        if importlib.util.find_spec(full) is None:
            continue
        module = importlib.import_module(full)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``trms-hil`` with ``argv``; return the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    errors = _user_error_types()
    try:
        return int(args._run(args) or 0)
    except errors as exc:
        code = getattr(exc, "exit_code", 2)
        print(f"trms-hil: error: {_one_line(exc)}", file=sys.stderr)
        return int(code)
    except FileNotFoundError as exc:
        print(f"trms-hil: error: file not found: {exc.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `trms-hil ... | head`: the reader left; no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
