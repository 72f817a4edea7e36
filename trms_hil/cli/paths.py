"""Output-path checks shared by the commands: one line and exit 2 before any work starts.

``demo``, ``analyze`` and ``compare`` take ``--out DIR``; ``export`` takes a file. An
existing file where a directory is expected (or a directory where a file is), or a parent
that is a file, is bad input, not a traceback from ``mkdir`` half-way through a run.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["check_output_dir", "check_output_file"]


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """``path`` usable as an output directory: absent (created later) or a directory.

    Raises
    ------
    TrmsError
        An existing file where a directory is expected, or an ancestor that is a file.
    """
    from trms_hil.core.errors import TrmsError

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise TrmsError(f"{option} {p}: exists and is not a directory")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise TrmsError(f"{option} {p}: {parent} is not a directory")
            break
    return p


def check_output_file(path: str | Path, option: str) -> Path:
    """``path`` as a file to (over)write: not a directory, in an existing directory.

    Raises
    ------
    TrmsError
        A directory where a file is expected, or a parent that is missing or a file.
    """
    from trms_hil.core.errors import TrmsError

    p = Path(path)
    if p.is_dir():
        raise TrmsError(f"{option} {p}: is a directory (give a file name)")
    parent = p.parent
    if not parent.exists():
        raise TrmsError(f"{option} {p}: directory {parent} does not exist")
    if not parent.is_dir():
        raise TrmsError(f"{option} {p}: {parent} is not a directory")
    return p
