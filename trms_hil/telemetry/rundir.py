"""Run directories: created exclusively, written without following symlinks.

A run directory belongs to one run. :meth:`RunDir.create` makes it with ``mkdir`` (an
existing empty directory is taken as it is; one with files is refused unless asked:
``--force`` removes the known run files first, by ``unlink``, which removes a symlink
rather than following it) and keeps a directory file descriptor; every file of the run is then created through it with
``O_CREAT | O_EXCL | O_NOFOLLOW``, so an existing file or a planted symlink is an error,
never overwritten or followed. Small files (``summary.json``, ``metrics.json``) are written
atomically (a temporary file, fsync, rename).

Every failure is one line (:class:`RunDirError`, exit code 2): an existing directory, a
parent that is a file, a read-only file system, a full disk.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path
from typing import Any, BinaryIO

from trms_hil.core.errors import TrmsError

__all__ = ["RUN_FILES", "RunDir", "RunDirError"]

#: The files a run writes (what ``--force`` removes before a new run).
RUN_FILES = (
    "telemetry.arrows",
    "events.arrows",
    "recorder.json",
    "summary.json",
    "metrics.json",
    "telemetry.rrd",
    "traffic.tlog",
    "traffic.log",
)

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_DIRECTORY = getattr(os, "O_DIRECTORY", 0)


class RunDirError(TrmsError):
    """A run directory cannot be created or written (one line; exit code 2)."""


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


class RunDir:
    """An open run directory (see the module docstring). Use :meth:`create`."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd: int | None = fd

    @classmethod
    def create(cls, path: str | os.PathLike[str], *, force: bool = False) -> RunDir:
        """Create ``path`` as a new run directory (parents as needed).

        With ``force``, an existing run directory is reused after its run files
        (:data:`RUN_FILES`) are removed; anything else in it is left alone.

        Raises
        ------
        RunDirError
            The directory exists (without ``force``), is not a directory (or a symlink),
            or cannot be created.
        """
        p = Path(path)
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            st = None
        except OSError as exc:
            raise RunDirError(f"run directory {p}: cannot use it ({_why(exc)})") from None
        if st is not None:
            if not stat.S_ISDIR(st.st_mode):
                kind = "a symlink" if stat.S_ISLNK(st.st_mode) else "not a directory"
                raise RunDirError(f"run directory {p}: exists and is {kind}")
            fd = cls._open_dir(p)
            if not force:
                if not os.listdir(fd):  # an empty directory holds nothing to lose
                    return cls(p, fd)
                os.close(fd)
                raise RunDirError(
                    f"run directory {p} exists: choose a new --out, or --force to replace its run files"
                )
            for name in RUN_FILES:
                try:
                    os.unlink(name, dir_fd=fd)  # a symlink is removed, never followed
                except FileNotFoundError:
                    pass
                except IsADirectoryError:
                    os.close(fd)
                    raise RunDirError(f"run directory {p}: {name} is a directory") from None
                except OSError as exc:
                    os.close(fd)
                    raise RunDirError(f"run directory {p}: cannot remove {name} ({_why(exc)})") from None
            return cls(p, fd)
        try:
            if p.parent != p:
                p.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(p, 0o755)
        except FileExistsError:
            raise RunDirError(f"run directory {p} exists: choose a new --out") from None
        except OSError as exc:
            raise RunDirError(f"run directory {p}: cannot create it ({_why(exc)})") from None
        return cls(p, cls._open_dir(p))

    @classmethod
    def open_existing(cls, path: str | os.PathLike[str]) -> RunDir:
        """An existing run directory, as it is (to add a file to a finished run).

        Raises
        ------
        RunDirError
            Missing, a symlink, or not a directory.
        """
        p = Path(path)
        try:
            st = os.lstat(p)
        except OSError as exc:
            raise RunDirError(f"run directory {p}: cannot use it ({_why(exc)})") from None
        if not stat.S_ISDIR(st.st_mode):
            raise RunDirError(f"run directory {p}: not a directory")
        return cls(p, cls._open_dir(p))

    @staticmethod
    def _open_dir(p: Path) -> int:
        try:
            return os.open(p, os.O_RDONLY | _DIRECTORY | _NOFOLLOW | _CLOEXEC)
        except OSError as exc:
            raise RunDirError(f"run directory {p}: cannot open it ({_why(exc)})") from None

    @property
    def fd(self) -> int:
        if self._fd is None:
            raise RunDirError(f"run directory {self.path}: closed")
        return self._fd

    def open_fd(self, name: str) -> int:
        """Create the new file ``name`` (exclusively, not following a symlink); its fd.

        Raises
        ------
        RunDirError
            It exists, or it cannot be created.
        """
        if "/" in name or name in ("", ".", ".."):
            raise RunDirError(f"run directory {self.path}: bad file name {name!r}")
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC
        try:
            return os.open(name, flags, 0o644, dir_fd=self.fd)
        except FileExistsError:
            raise RunDirError(f"{self.path / name}: exists (a run file is never overwritten)") from None
        except OSError as exc:
            raise RunDirError(f"{self.path / name}: cannot create it ({_why(exc)})") from None

    def open_new(self, name: str) -> BinaryIO:
        """:meth:`open_fd` as an unbuffered binary file object."""
        return os.fdopen(self.open_fd(name), "wb", buffering=0)

    def write_text(self, name: str, text: str) -> None:
        """Write ``name`` atomically: a temporary file, fsync, rename over ``name``.

        Raises
        ------
        RunDirError
            The file cannot be written (full disk, read-only ...); nothing half-written
            is left behind.
        """
        tmp = f".{name}.{os.getpid()}.tmp"
        data = text.encode()
        try:
            fd = self.open_fd(tmp)
            try:
                view = memoryview(data)
                while view:
                    n = os.write(fd, view)
                    view = view[n:]
                os.fsync(fd)
            finally:
                os.close(fd)
            os.rename(tmp, name, src_dir_fd=self.fd, dst_dir_fd=self.fd)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp, dir_fd=self.fd)
            raise RunDirError(f"{self.path / name}: cannot write it ({_why(exc)})") from None
        except RunDirError:
            with contextlib.suppress(OSError):
                os.unlink(tmp, dir_fd=self.fd)
            raise

    def discard_if_empty(self) -> None:
        """Remove the directory again if nothing was written in it (a run that did not
        start leaves no empty run directory behind)."""
        with contextlib.suppress(OSError):
            if not os.listdir(self.fd):
                os.rmdir(self.path)
        self.close()

    def close(self) -> None:
        """Close the directory descriptor (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __enter__(self) -> RunDir:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __fspath__(self) -> str:
        return str(self.path)

    def __truediv__(self, name: Any) -> Path:
        return self.path / name

    def __str__(self) -> str:
        return str(self.path)

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"
