"""Frame-by-frame estimation over a stream of range measurements (sans-IO).

:class:`FrameEstimator` holds a :class:`~agent.estimation.RangeTable` and the previous frame's solution,
which starts the next frame's fit (robots move a few centimetres per frame, so one or two Gauss-Newton steps
suffice and the relative frame stays put from frame to frame). Time is passed in.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from agent.estimation import Estimate, EstimatorConfig, RangeTable, estimate
from protocol.logs import FrameRecord
from protocol.types import RangeMeasurement


@dataclass(frozen=True)
class FrameConfig:
    """How measurements become frames."""

    period_s: float = 0.1
    """Time between frames (seconds)."""
    max_age_s: float = 0.5
    """A pair's latest range is used while it is at most this old (seconds)."""
    estimator: EstimatorConfig = EstimatorConfig()
    """Estimation method and thresholds."""


class FrameEstimator:
    """Turns measurements into estimates, one frame at a time."""

    def __init__(self, config: FrameConfig = FrameConfig()) -> None:  # noqa: B008 (frozen value)
        self.config = config
        self.table = RangeTable()
        self._previous: dict[str, np.ndarray] = {}

    def add(self, measurements: Iterable[RangeMeasurement]) -> None:
        """Record measurements (validated by the caller)."""
        self.table.extend(measurements)

    def frame(self, now: float, ids: Sequence[str] | None = None) -> Estimate:
        """Estimate the frame ending at ``now`` for ``ids`` (default: every node seen so far)."""
        if ids is None:
            ids = sorted(self.table.nodes, key=_natural)
        ids = tuple(ids)
        dist = self.table.snapshot(now, self.config.max_age_s, ids)
        init = None
        if ids and all(node in self._previous for node in ids):
            init = np.array([self._previous[node] for node in ids])
        result = estimate(dist, ids, self.config.estimator, init=init)
        placed = np.isfinite(result.positions).all(1)
        self._previous = {node: result.positions[k] for k, node in enumerate(ids) if placed[k]}
        self.table.prune(now, self.config.max_age_s)
        return result


def to_record(t: float, result: Estimate) -> FrameRecord:
    """The formats.md frame record of an estimate."""
    return FrameRecord(
        t=float(t),
        positions=result.position_map(),
        excluded=tuple(result.excluded),
        scores=result.score_map(),
        links=tuple(result.links),
        biases=dict(result.biases) or None,
        offset=float(result.offset),
    )


def _natural(node: str):
    from protocol.logs import natural_key

    return natural_key(node)
