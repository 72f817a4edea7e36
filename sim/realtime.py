"""Real-time privileges of a process: SCHED_FIFO and locked memory, asked for where
permitted, never required.

:func:`acquire` tries, for the calling thread, ``sched_setscheduler(SCHED_FIFO,
priority)`` and, for the process, ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``;
a refusal is recorded in the returned :class:`Privileges` (for ``summary.json`` and the
end-of-run text), never raised. :meth:`Privileges.release` undoes what was granted.

Why ``MCL_ONFAULT``: a Python process with numpy, pyarrow and Rerun maps ~1.7 GB of
address space of which ~100 MB is resident; a plain ``mlockall`` faults all of it in
(measured: 14.7 s and 1.5 GB of RSS). With ``MCL_ONFAULT`` the resident pages are locked
at once and every page touched later is locked when first touched: nothing the loop uses
can be paged out, at no start-up cost. Without ``MCL_ONFAULT`` (Linux < 4.4) memory is
not locked.

Only the calling thread is raised to SCHED_FIFO: the service's loop thread (the
recorder's writer, the status line, Rerun's threads stay SCHED_OTHER; threads created
*after* :func:`acquire` on this thread inherit the policy, so start them first).

Imports the standard library only (the virtual rig uses it too).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import os
import resource
from dataclasses import asdict, dataclass

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
#: The default SCHED_FIFO priority (1..99; PREEMPT_RT kernels run IRQ threads at 50).
DEFAULT_PRIORITY = 50
#: The virtual rig's process, one below the service's loop: where the two share a core,
#: the loop preempts the rig instead of waiting for its step to end (the rig's samples
#: carry their rig time, a late send costs nothing). At equal priorities, 6 interleaved
#: 5 s pairs at 1 kHz: 163 late cycles against 118 with the rig one below (bare timer 81).
DEFAULT_RIG_PRIORITY = DEFAULT_PRIORITY - 1


@dataclass(frozen=True)
class Privileges:
    """What :func:`acquire` asked for and what was granted.

    Attributes
    ----------
    sched_fifo : bool
        The calling thread runs SCHED_FIFO at ``priority``.
    priority : int
        The priority asked for (0: not asked).
    sched_error : str
        Why SCHED_FIFO was refused ("" when granted or not asked).
    mlockall : bool
        The process's memory is locked (on fault).
    mlock_asked : bool
    mlock_error : str
        Why locking was refused.
    helper_threads : tuple of int
        Native ids of the process's other Python threads raised to SCHED_FIFO 1 by
        :meth:`raise_helpers` (they take the GIL: see there).
    """

    sched_fifo: bool = False
    priority: int = 0
    sched_error: str = ""
    mlockall: bool = False
    mlock_asked: bool = False
    mlock_error: str = ""
    helper_threads: tuple[int, ...] = ()

    def to_json(self) -> dict[str, object]:
        """JSON-ready dict."""
        return asdict(self)

    def describe(self) -> str:
        """One line: what was granted, and why not otherwise."""
        if not self.priority:
            fifo = "SCHED_FIFO not asked"
        elif self.sched_fifo:
            fifo = f"SCHED_FIFO {self.priority} granted"
        else:
            fifo = f"SCHED_FIFO refused ({self.sched_error})"
        if not self.mlock_asked:
            lock = "memory locking not asked"
        elif self.mlockall:
            lock = "memory locked (mlockall, on fault)"
        else:
            lock = f"memory not locked ({self.mlock_error})"
        helpers = f"; {len(self.helper_threads)} helper threads at SCHED_FIFO 1" if self.helper_threads else ""
        return f"{fifo}{helpers}; {lock}"

    def raise_helpers(self, native_ids: list[int]) -> Privileges:
        """Raise the process's other Python threads to SCHED_FIFO 1 (only when this
        thread got SCHED_FIFO); returns the updated record.

        Why: a Python thread holds the GIL while it runs, and a SCHED_OTHER thread
        holding it can be preempted by any other process's thread; the SCHED_FIFO loop
        thread then waits for the GIL for as long (a priority inversion: tens of ms on a
        loaded machine). At SCHED_FIFO 1 the helpers still yield the CPU to the loop
        thread and to nothing of normal priority.
        """
        if not self.sched_fifo:
            return self
        raised = []
        for tid in native_ids:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(1))
                raised.append(tid)
            except OSError:  # gone meanwhile, or refused: it stays as it is
                pass
        return dataclasses.replace(self, helper_threads=tuple(raised))

    def release(self) -> None:
        """Back to SCHED_OTHER and unlocked memory (what was granted only)."""
        for tid in self.helper_threads:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        if self.sched_fifo:
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        if self.mlockall:
            _libc().munlockall()


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def acquire(priority: int = DEFAULT_PRIORITY, lock_memory: bool = True) -> Privileges:
    """Ask for SCHED_FIFO at ``priority`` (0: do not ask) and locked memory; see the module
    docstring. Never raises for a refusal."""
    fifo, sched_error = False, ""
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            fifo = True
        except (OSError, AttributeError, ValueError) as exc:
            sched_error = _why(exc, resource.RLIMIT_RTPRIO, "RLIMIT_RTPRIO", "CAP_SYS_NICE")
    locked, mlock_error = False, ""
    if lock_memory:
        try:
            libc = _libc()
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
                locked = True
            else:
                err = ctypes.get_errno()
                mlock_error = _why(OSError(err, os.strerror(err)), resource.RLIMIT_MEMLOCK,
                                   "RLIMIT_MEMLOCK", "CAP_IPC_LOCK")  # fmt: skip
        except (OSError, AttributeError) as exc:  # no libc symbol: not Linux
            mlock_error = str(exc)
    return Privileges(fifo, int(priority), sched_error, locked, lock_memory, mlock_error)


def _why(exc: BaseException, rlimit: int, rname: str, cap: str) -> str:
    text = getattr(exc, "strerror", None) or str(exc)
    try:
        soft, _hard = resource.getrlimit(rlimit)
        lim = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    except (OSError, ValueError):
        lim = "?"
    return f"{text}; {rname} {lim}, needs it raised or {cap}"


__all__ = ["DEFAULT_PRIORITY", "DEFAULT_RIG_PRIORITY", "Privileges", "acquire"]
