"""Where batches run: in this process, on a LocalCluster on 127.0.0.1, or on a running
``dask.distributed`` scheduler.

A task is a batch of loops (a hundred or more plants), never a single run: the work is
split into :func:`chunks` (about four per worker) and each chunk is one call of a
module-level function on a worker. Workers need ``trms-hil`` installed (the same
version); the compiled kernel is loaded from numba's on-disk cache where the package
directory is shared, else compiled once per worker, and a worker keeps the prepared
engine of the last few (controllers, scenario) pairs between its tasks.

    with open_executor(workers=2) as ex:          # LocalCluster, 2 processes, 127.0.0.1
        results = ex.map(fn, payloads, progress=cb)
    with open_executor(scheduler="tcp://10.0.0.5:8786") as ex:   # a lab's cluster
        ...
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from trms_hil.core.errors import ConfigError

__all__ = ["Executor", "chunks", "open_executor"]

T = TypeVar("T")
R = TypeVar("R")


def chunks(
    n: int, workers: int, *, min_size: int = 50, max_size: int = 500, per_worker: int = 4
) -> list[range]:
    """Split ``range(n)`` into batches for ``workers``: about ``per_worker`` per worker
    (so that a worker slowed by other load does not hold the whole run back), each
    between ``min_size`` and ``max_size`` loops (fewer when ``n`` is small)."""
    if n <= 0:
        return []
    size = math.ceil(n / max(1, per_worker * workers))
    size = max(min(size, max_size), min(min_size, n))
    return [range(lo, min(n, lo + size)) for lo in range(0, n, size)]


class Executor:
    """Maps a function over payloads, in process or on a dask client."""

    def __init__(self, client: Any = None, workers: int = 1, where: str = "in process") -> None:
        self.client = client
        self.workers = workers
        self.where = where

    def map(
        self,
        fn: Callable[[T], R],
        payloads: Sequence[T],
        progress: Callable[[int, R], None] | None = None,
    ) -> list[R]:
        """``[fn(p) for p in payloads]``; ``progress(i, result)`` as each one completes."""
        if self.client is None:
            out = []
            for i, p in enumerate(payloads):
                r = fn(p)
                out.append(r)
                if progress is not None:
                    progress(i, r)
            return out
        from distributed import as_completed

        futures = self.client.map(fn, list(payloads), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(futures)
        for fut in as_completed(futures):
            i = index[fut.key]
            results[i] = fut.result()
            if progress is not None:
                progress(i, results[i])
        return results


def _check_scheduler(address: str) -> str:
    if not address.startswith(("tcp://", "tls://", "inproc://", "ucx://", "ws://", "wss://")):
        raise ConfigError(
            f"--scheduler: expected a dask scheduler address such as tcp://HOST:8786, got "
            f"{address!r}"
        )
    return address


@contextmanager
def open_executor(
    workers: int | None = None, scheduler: str | None = None, *, timeout_s: float = 30.0
) -> Iterator[Executor]:
    """An :class:`Executor`.

    Parameters
    ----------
    workers : int, optional
        Without ``scheduler``: None or 0 runs in this process; N >= 1 starts a
        ``LocalCluster`` of N single-threaded worker processes bound to 127.0.0.1 (no
        dashboard), closed on exit.
    scheduler : str, optional
        Address of a running scheduler (``dask scheduler``; workers started with ``dask
        worker ADDRESS``); ``workers`` is then ignored.

    Raises
    ------
    ConfigError
        Bad address, negative workers, or dask not installed.
    """
    if workers is not None and workers < 0:
        raise ConfigError(f"--workers must be >= 0, got {workers}")
    if scheduler is None and not workers:
        yield Executor()
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - dask is a dependency
        raise ConfigError("dask.distributed is not installed (pip install distributed)") from None
    import logging

    if scheduler is not None:
        addr = _check_scheduler(scheduler)
        try:
            client = Client(addr, timeout=timeout_s)
        except OSError as exc:
            raise ConfigError(f"--scheduler {addr}: cannot connect ({exc})") from None
        try:
            n = len(client.scheduler_info().get("workers", {}))
            yield Executor(client, max(1, n), f"scheduler {addr} ({n} workers)")
        finally:
            client.close()
        return
    assert workers is not None
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        scheduler_port=0,
        dashboard_address=None,
        silence_logs=logging.ERROR,
        env={"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"},
    )
    client = Client(cluster)
    try:
        yield Executor(client, workers, f"LocalCluster, {workers} workers on 127.0.0.1")
    finally:
        client.close()
        cluster.close()
