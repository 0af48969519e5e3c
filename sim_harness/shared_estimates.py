"""Estimates shared by the agents of one process: the estimator memoised on its exact inputs.

An in-process swarm (:class:`sim_harness.swarm.Swarm`) hands one :class:`SharedEstimates` to all its
agents as their estimator (:class:`agent.core.Estimator`); agents on separate robots never need it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from agent.estimation import Estimate, EstimatorConfig, estimate
from agent.estimation.refine import Fit
from agent.estimation.temporal import FrameEvidence, frame_evidence


class SharedEstimates:
    """:func:`agent.estimation.estimate` memoised on its exact inputs, for many agents in one process.

    Honest agents of an in-process swarm hold the same ranges, so most of their frames have bit-identical
    inputs (distance matrix, ids, warm start, configuration) and therefore identical results; computing
    each once lets one process simulate many robots in real time. Results are shared read-only values.
    Warm starts are handed in canonical coordinates (:func:`agent.tracker.canonical_start`), so an agent
    whose frame differed once (a report reached it late) shares again from the frame after its inputs
    match again (README, Measured, for how many estimates that saves). Agents on separate robots compute
    every frame themselves: :attr:`misses` counts the estimates actually computed, :attr:`hits` the ones
    served from memory.

    An :class:`sim_harness.estimate_pool.EstimatePool` computes the estimates of prepared frames
    (:meth:`AgentCore.prepare`) in worker processes and holds them here (:meth:`hold`), so that the
    frames find them in memory.

    Args:
        maxsize: results remembered (the oldest dropped first).
    """

    def __init__(self, maxsize: int = 256) -> None:
        self.maxsize = maxsize
        self._memo: dict[tuple, Estimate | FrameEvidence] = {}
        self.hits = 0
        """Estimates served from memory."""
        self.misses = 0
        """Estimates computed (here, or elsewhere and then held: :meth:`hold`)."""

    @staticmethod
    def key(
        dist: np.ndarray,
        ids: tuple[str, ...],
        config: EstimatorConfig,
        init: np.ndarray | None,
        exclude: tuple[str, ...] = (),
    ) -> tuple:
        """The memo key of an estimator call: its exact inputs."""
        return (
            ids,
            config,
            tuple(exclude),
            np.ascontiguousarray(dist, dtype=float).tobytes(),
            None if init is None else np.ascontiguousarray(init, dtype=float).tobytes(),
        )

    def __call__(
        self,
        dist: np.ndarray,
        ids: tuple[str, ...],
        config: EstimatorConfig,
        init: np.ndarray | None,
        exclude: tuple[str, ...] = (),
    ) -> Estimate:
        key = self.key(dist, ids, config, init, exclude)
        return self._remembered(key, lambda: estimate(dist, ids, config, init=init, exclude=exclude))

    @staticmethod
    def evidence_key(
        dist,
        ids,
        positions,
        offset,
        sigma,
        alarmed=(),
        bias_start=None,
        estimate_offset: bool = False,
        latest: tuple[np.ndarray, np.ndarray] | None = None,
        hypotheses: dict[str, tuple[float, float]] | None = None,
        fault_free: Fit | None = None,
    ) -> tuple:
        """The memo key of a :meth:`frame_evidence` call: its exact inputs, but for ``fault_free`` (the fit of
        the estimate whose ``positions`` are, which they stand for)."""
        newest = (
            None if latest is None else tuple(np.ascontiguousarray(a, dtype=float).tobytes() for a in latest)
        )
        return (
            "evidence",
            tuple(ids),
            np.ascontiguousarray(dist, dtype=float).tobytes(),
            np.ascontiguousarray(positions, dtype=float).tobytes(),
            float(offset),
            float(sigma),
            tuple(alarmed),
            tuple(sorted((bias_start or {}).items())),
            bool(estimate_offset),
            newest,
            tuple(sorted((hypotheses or {}).items())),
        )

    def holds(self, key: tuple) -> bool:
        """Whether the result for ``key`` is held."""
        return key in self._memo

    def hold(self, key: tuple, value: Estimate | FrameEvidence) -> None:
        """Hold ``value``, computed elsewhere, as the result for ``key`` (counted as computed)."""
        self.misses += 1
        self._hold(key, value)

    def _remembered(self, key: tuple, compute: Callable[[], Estimate | FrameEvidence]):
        """The value held for ``key``, else ``compute()`` (held from then on; the oldest is dropped)."""
        found = self._memo.get(key)
        if found is not None:
            self.hits += 1
            return found
        self.misses += 1
        value = compute()
        self._hold(key, value)
        return value

    def _hold(self, key: tuple, value: Estimate | FrameEvidence) -> None:
        if key in self._memo:
            return
        if len(self._memo) >= self.maxsize:
            self._memo.pop(next(iter(self._memo)))
        self._memo[key] = value

    def frame_evidence(
        self,
        dist: np.ndarray,
        ids: tuple[str, ...],
        positions: np.ndarray,
        offset: float,
        sigma: float,
        alarmed=(),
        bias_start=None,
        estimate_offset: bool = False,
        latest: tuple[np.ndarray, np.ndarray] | None = None,
        hypotheses: dict[str, tuple[float, float]] | None = None,
        fault_free: Fit | None = None,
    ) -> FrameEvidence:
        """:func:`agent.estimation.temporal.frame_evidence` memoised on its exact inputs (agents with the
        same frame and the same alarms share it; each agent's detector keeps its own state)."""
        key = self.evidence_key(
            dist, ids, positions, offset, sigma, alarmed, bias_start, estimate_offset, latest, hypotheses
        )
        return self._remembered(
            key,
            lambda: frame_evidence(
                dist,
                ids,
                positions,
                offset,
                sigma,
                alarmed,
                bias_start,
                estimate_offset=estimate_offset,
                latest=latest,
                hypotheses=hypotheses,
                fault_free=fault_free,
            ),
        )
