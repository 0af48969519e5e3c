"""Threads of the numerical libraries: BLAS on one thread, as every agent process and worker runs it."""

from __future__ import annotations

import os


def limit_blas_threads() -> None:
    """Run BLAS on one thread (``UWB_SWARM_BLAS_THREADS`` overrides).

    Every matrix of a frame is small (a few hundred rows at most); a multi-threaded BLAS spends more on
    waking threads than on arithmetic and, with one agent per core, competes with the other agents.
    """
    import numpy  # noqa: F401 (loads the BLAS the limit applies to; only once a command runs)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=int(os.environ.get("UWB_SWARM_BLAS_THREADS", "1")), user_api="blas")
