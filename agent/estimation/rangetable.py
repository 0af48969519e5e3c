"""Latest range per pair, age-limited: the distance matrix an estimation frame starts from.

Sans-IO: measurements and the current time are passed in.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from protocol.types import MAX_RANGE_M, RangeMeasurement


class RangeTable:
    """Latest measured range per directed pair, combined per unordered pair when a frame is taken.

    Both directions of a pair measure the same distance. :meth:`snapshot` averages the latest value of each
    direction that is no older than ``max_age`` (one value when only one direction is fresh); pairs with no
    fresh value are NaN. A measurement older than the one held for its direction is ignored, so small
    reordering of the input is harmless.
    """

    def __init__(self) -> None:
        self._latest: dict[tuple[str, str], tuple[float, float]] = {}
        self._nodes: set[str] = set()
        self.rejected = 0
        """Measurements refused by :meth:`add` (non-finite, negative or absurd, or a node to itself)."""

    def __len__(self) -> int:
        return len(self._latest)

    @property
    def nodes(self) -> frozenset[str]:
        """Every node id seen so far."""
        return frozenset(self._nodes)

    def add(self, m: RangeMeasurement) -> bool:
        """Record one measurement; returns False (and counts it) when it is not a usable range."""
        if not (math.isfinite(m.t) and math.isfinite(m.range_m) and 0.0 <= m.range_m <= MAX_RANGE_M) or (
            m.src == m.dst
        ):
            self.rejected += 1
            return False
        key = (m.src, m.dst)
        held = self._latest.get(key)
        if held is None or m.t >= held[0]:
            self._latest[key] = (m.t, m.range_m)
        self._nodes.add(m.src)
        self._nodes.add(m.dst)
        return True

    def extend(self, measurements: Iterable[RangeMeasurement]) -> None:
        """Record many measurements."""
        for m in measurements:
            self.add(m)

    def forget(self, node: str) -> None:
        """Drop every value that involves ``node`` (e.g. when it leaves the swarm)."""
        self._latest = {k: v for k, v in self._latest.items() if node not in k}
        self._nodes.discard(node)

    def prune(self, now: float, max_age: float) -> None:
        """Drop values older than ``max_age`` at time ``now`` (bounded memory for long runs)."""
        self._latest = {k: v for k, v in self._latest.items() if now - v[0] <= max_age}

    def snapshot(self, now: float, max_age: float, ids: Sequence[str]) -> np.ndarray:
        """Distance matrix (N, N) for ``ids`` at time ``now``: symmetric, zero diagonal, NaN where unknown."""
        index = {node: k for k, node in enumerate(ids)}
        n = len(ids)
        total = np.zeros((n, n))
        count = np.zeros((n, n))
        for (src, dst), (t, value) in self._latest.items():
            if now - t > max_age or t > now:
                continue
            i = index.get(src)
            j = index.get(dst)
            if i is None or j is None:
                continue
            total[i, j] += value
            total[j, i] += value
            count[i, j] += 1
            count[j, i] += 1
        with np.errstate(invalid="ignore", divide="ignore"):
            dist = total / count
        np.fill_diagonal(dist, 0.0)
        return dist
