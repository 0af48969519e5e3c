"""Frames estimated in worker processes while the agents' event loop goes on.

The agents of one process (an in-process swarm) share their estimates
(:class:`sim_harness.shared_estimates.SharedEstimates`): the first agent to take a frame computes it and the
others find it in memory. Computed on the event loop, that estimate holds up every agent of the process
meanwhile: their messages wait, and so do their frames. A frame with a fault costs the estimator several
times a clean one (a node-hypothesis search), and on a 32-agent process those frames were the slots missed.

:class:`EstimatePool` moves the computation to worker processes. An agent whose frame is due prepares it
(:meth:`agent.core.AgentCore.prepare`: the snapshot is taken then), hands the estimator call to the pool
(:meth:`EstimatePool.prefetch`) and runs the frame when the estimate is held; an agent that prepares the
same call meanwhile waits for the same computation. A frame with evidence over frames hands out what its
frame evidence needs as well (:class:`agent.tracker.EvidenceCall`): the worker computes both, and only the
agent's own detector update is left to the loop. Messages keep being handled while the estimate is
computed; they count for the frames after it, as they would have had the frame run at once. A worker runs
the same code on the same inputs (with BLAS on one thread, as the agents' process), so the results are
those of computing on the loop.

Workers are started with ``spawn`` (the agents' process runs Zenoh threads, which ``fork`` would copy in an
unknown state) when the pool starts, and stopped when it closes. As with any ``spawn`` start, a script that
starts a pool must guard its entry point (``if __name__ == "__main__":``): each worker imports the script.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import logging
import multiprocessing
import time

import numpy as np

from agent.estimation import Estimate, EstimatorConfig
from agent.estimation.temporal import FrameEvidence, frame_evidence
from agent.threads import limit_blas_threads
from agent.tracker import EstimateCall, estimate_frame, evidence_arguments
from sim_harness.errors import HarnessError
from sim_harness.shared_estimates import SharedEstimates

log = logging.getLogger(__name__)


def _timed_estimate(call: EstimateCall) -> tuple[Estimate, tuple | None, FrameEvidence | None, float]:
    """The estimate of ``call``, the arguments and result of its frame evidence when it has some, and the
    process time they took (in a worker)."""
    start = time.process_time()
    result = estimate_frame(call.dist, call.ids, call.config, call.init, call.exclude)
    arguments = evidence = None
    if call.evidence is not None:
        arguments = evidence_arguments(call.evidence, call.dist, call.ids, result)
        if arguments is not None:
            evidence = frame_evidence(*arguments[0], **arguments[1])
    return result, arguments, evidence, time.process_time() - start


def _start_worker() -> None:
    """Set a worker up as the agents' process is: BLAS on one thread."""
    limit_blas_threads()


def _warm_up() -> int:
    """Import the estimator's code and run it once (the first call of a process is slow)."""
    ids = ("1", "2", "3", "4")
    xy = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    estimate_frame(dist, ids, EstimatorConfig(), None, ())
    return 0


class EstimatePoolError(HarnessError, RuntimeError):
    """The estimate workers could not be started."""


class EstimatePool:
    """Worker processes that compute prepared estimator calls into a :class:`SharedEstimates` memo.

    Use as an async context manager (or :meth:`start` and :meth:`close`).

    Args:
        shared: the memo the agents' frames read.
        workers: worker processes (>= 1).
    """

    def __init__(self, shared: SharedEstimates, workers: int = 1) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        self.shared = shared
        self.workers = workers
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None
        self._landing: dict[tuple, asyncio.Future] = {}
        self.cpu_s = 0.0
        """Process time the workers spent on the estimates they computed, seconds."""
        self.computed = 0
        """Estimates computed by the workers (each with its frame evidence, when it has some)."""
        self.failed = 0
        """Estimates whose computation raised or could not start (the frame then computes on the loop)."""
        self._warned = False

    async def __aenter__(self) -> EstimatePool:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def start(self) -> None:
        """Start the workers and wait until each has run the estimator once.

        Raises:
            EstimatePoolError: a worker did not start (the pool is closed again).
        """
        if self._executor is not None:
            return
        self._executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
        )
        loop = asyncio.get_running_loop()
        warm = [loop.run_in_executor(self._executor, _warm_up) for _ in range(self.workers)]
        try:
            await asyncio.gather(*warm)
        except concurrent.futures.BrokenExecutor as exc:
            await self.close()
            raise EstimatePoolError(
                "the estimate workers did not start; a script that starts them must guard its entry point "
                'with `if __name__ == "__main__":` (each worker imports the script), see the traceback '
                "above for what else went wrong"
            ) from exc

    async def close(self) -> None:
        """Stop the workers (computations under way are abandoned) and wait for them to exit."""
        executor, self._executor = self._executor, None
        if executor is None:
            return
        for landing in list(self._landing.values()):
            landing.cancel()
        self._landing.clear()
        await asyncio.to_thread(executor.shutdown, wait=True, cancel_futures=True)

    def prefetch(self, call: EstimateCall) -> asyncio.Future | None:
        """Start computing ``call`` in a worker, unless its result is held or already on its way (asked for
        by another agent); the future to wait for, or None when the result is held or the pool is closed.
        Once the future is done the result is held (a computation that raised leaves nothing held). Call
        from the event loop."""
        if self._executor is None:
            return None
        key = self.shared.key(call.dist, call.ids, call.config, call.init, call.exclude)
        if self.shared.holds(key):
            return None
        landing = self._landing.get(key)
        if landing is None:
            loop = asyncio.get_running_loop()
            try:
                landing = loop.run_in_executor(self._executor, _timed_estimate, call)
            except RuntimeError as exc:  # the pool broke (a worker died) or is shutting down
                self._failure(exc)
                return None
            self._landing[key] = landing
            landing.add_done_callback(functools.partial(self._landed, key))
        return landing

    def _landed(self, key: tuple, landing: asyncio.Future) -> None:
        self._landing.pop(key, None)
        if landing.cancelled():
            return
        if landing.exception() is not None:
            self._failure(landing.exception())
            return
        value, arguments, evidence, cpu_s = landing.result()
        self._warned = False
        self.cpu_s += cpu_s
        self.computed += 1
        self.shared.hold(key, value)
        if evidence is not None:
            positional, keywords = arguments
            self.shared.hold(self.shared.evidence_key(*positional, **keywords), evidence)

    def _failure(self, exc: BaseException) -> None:
        self.failed += 1
        if not self._warned:  # once until a computation succeeds again
            self._warned = True
            log.warning("estimate worker: %r; frames are estimated on the event loop meanwhile", exc)
