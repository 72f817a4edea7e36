"""Shared test configuration.

BLAS is limited to one thread for the whole suite: the matrices here are small and
OpenBLAS threading only adds contention on these 2-core machines.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

from threadpoolctl import threadpool_limits

threadpool_limits(1)
