"""Reading a TOML file with one-line errors; shared by every loader of the project
(parameters, scenarios, rig config, service config, design specs)."""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from sim.errors import ConfigError


def read_toml(
    path: str | os.PathLike[str], what: str = "file", error: type[ConfigError] = ConfigError
) -> dict[str, Any]:
    """Parse ``path`` as TOML.

    Parameters
    ----------
    path : path
    what : str
        What the file is, for the message ("scenario file", "spec" ...).
    error : type
        The ConfigError subclass to raise (trms_hil passes its own).

    Raises
    ------
    ConfigError
        The file is missing or unreadable, or is not valid TOML (one line).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{what} not found: {p} (cannot read it)") from None
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise error(f"{p}: cannot read {what} ({reason})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML (TOML syntax error: {exc})") from None
