"""Latest range per pair, age-limited: the distance matrix an estimation frame starts from.

Sans-IO: measurements and the current time are passed in.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Sequence

import numpy as np

from protocol.logs import natural_key
from protocol.types import MAX_RANGE_M, RangeMeasurement

_NONE = -math.inf
"""Time of a directed pair with no value held."""


class RangeTable:
    """Latest measured range per directed pair, combined per unordered pair when a frame is taken.

    Both directions of a pair measure the same distance. :meth:`snapshot` averages the latest value of each
    direction that is no older than ``max_age`` (one value when only one direction is fresh); pairs with no
    fresh value are NaN. A measurement older than the one held for its direction is ignored, so small
    reordering of the input is harmless.

    The values are held in two square tables (time and range per directed pair, a row and a column per
    node) stored flat in :class:`array.array` buffers: recording a measurement costs two item accesses, and
    a frame's matrix is taken with a few array operations on views of the buffers, without copying them.
    """

    def __init__(self) -> None:
        self._index: dict[str, int] = {}
        self._free: list[int] = []
        self._cap = 0
        self._t = array("d")
        self._r = array("d")
        self._ordered: tuple[str, ...] | None = None
        self._gather: tuple[tuple[str, ...], int, np.ndarray] | None = None
        self.rejected = 0
        """Measurements refused by :meth:`add` (non-finite, negative or absurd, or a node to itself)."""

    def __len__(self) -> int:
        """Directed pairs with a value held."""
        return int(np.count_nonzero(self._times() != _NONE)) if self._cap else 0

    @property
    def nodes(self) -> frozenset[str]:
        """Every node id seen so far (and not forgotten)."""
        return frozenset(self._index)

    def ordered_nodes(self) -> tuple[str, ...]:
        """:attr:`nodes` in natural order (:func:`protocol.logs.natural_key`), kept until a node comes or
        goes."""
        if self._ordered is None:
            self._ordered = tuple(sorted(self._index, key=natural_key))
        return self._ordered

    def add(self, m: RangeMeasurement) -> bool:
        """Record one measurement; returns False (and counts it) when it is not a usable range."""
        return self.add_range(m.t, m.src, m.dst, m.range_m)

    def add_range(self, t: float, src: str, dst: str, range_m: float) -> bool:
        """:meth:`add` of the measurement ``(t, src, dst, range_m)``, without building it."""
        if not (math.isfinite(t) and math.isfinite(range_m) and 0.0 <= range_m <= MAX_RANGE_M) or src == dst:
            self.rejected += 1
            return False
        index = self._index
        i = index.get(src)
        if i is None:
            i = self._slot(src)
        j = index.get(dst)
        if j is None:
            j = self._slot(dst)
        k = i * self._cap + j
        if t >= self._t[k]:
            self._t[k] = t
            self._r[k] = range_m
        return True

    def add_report(
        self, src: str, measurements: Iterable, oldest: float, newest: float, unordered: bool = False
    ) -> tuple[list[str], int]:
        """Record the measurements of one report of ``src``: items with ``peer``, ``range_m`` and ``t``
        (:class:`protocol.messages.Measurement`), each kept as :meth:`add_range` would when stamped within
        ``[oldest, newest]``; with ``unordered`` each pair is recorded under its nodes in sorted order.

        Returns:
            The peers of the measurements recorded, and how many were stamped after ``newest``.
        """
        index = self._index
        times, ranges, cap = self._t, self._r, self._cap
        used: list[str] = []
        future = 0
        for m in measurements:
            t = m.t
            if not oldest <= t <= newest:
                if t > newest:
                    future += 1
                continue
            peer, r = m.peer, m.range_m
            if not 0.0 <= r <= MAX_RANGE_M or peer == src:
                self.rejected += 1
                continue
            a, b = (peer, src) if unordered and peer < src else (src, peer)
            i = index.get(a)
            j = index.get(b)
            if i is None or j is None:
                if i is None:
                    i = self._slot(a)
                if j is None:
                    j = self._slot(b)
                times, ranges, cap = self._t, self._r, self._cap
            k = i * cap + j
            if t >= times[k]:
                times[k] = t
                ranges[k] = r
            used.append(peer)
        return used, future

    def _slot(self, node: str) -> int:
        """A row and column for a new node: a forgotten node's, or a new one (the tables grow by doubling)."""
        if self._free:
            k = self._free.pop()
        else:
            k = len(self._index)
            if k >= self._cap:
                self._resize(max(8, 2 * self._cap))
        self._index[node] = k
        self._ordered = self._gather = None
        return k

    def _resize(self, cap: int) -> None:
        old, n = self._cap, self._cap
        t = array("d", [_NONE]) * (cap * cap)
        r = array("d", [0.0]) * (cap * cap)
        for i in range(n):
            t[i * cap : i * cap + n] = self._t[i * old : i * old + n]
            r[i * cap : i * cap + n] = self._r[i * old : i * old + n]
        self._t, self._r, self._cap = t, r, cap

    def _gathered(self, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """The time and range tables of ``ids`` (unknown ids: no value); when every id is known, the flat
        positions gathered are kept for the next snapshot of the same ids."""
        n = len(ids)
        index = self._index
        rows = [index.get(node, -1) for node in ids]
        known = [k for k, i in enumerate(rows) if i >= 0]
        if len(known) == n:
            at = np.asarray(rows, dtype=np.intp)
            flat = (at[:, None] * self._cap + at[None, :]).ravel()
            self._gather = (tuple(ids), self._cap, flat)
            t = np.frombuffer(self._t, dtype=float).take(flat).reshape(n, n)
            r = np.frombuffer(self._r, dtype=float).take(flat).reshape(n, n)
            return t, r
        t = np.full((n, n), _NONE)
        r = np.zeros((n, n))
        if known:
            held = [rows[k] for k in known]
            at, into = np.ix_(held, held), np.ix_(known, known)
            t[into] = self._times()[at]
            r[into] = self._ranges()[at]
        return t, r

    def _times(self) -> np.ndarray:
        return np.frombuffer(self._t, dtype=float).reshape(self._cap, self._cap)

    def _ranges(self) -> np.ndarray:
        return np.frombuffer(self._r, dtype=float).reshape(self._cap, self._cap)

    def extend(self, measurements: Iterable[RangeMeasurement]) -> None:
        """Record many measurements."""
        for m in measurements:
            self.add(m)

    def forget(self, node: str) -> None:
        """Drop every value that involves ``node`` (e.g. when it leaves the swarm)."""
        k = self._index.pop(node, None)
        if k is None:
            return
        self._ordered = self._gather = None
        t = self._times()
        t[k, :] = _NONE
        t[:, k] = _NONE
        del t
        self._free.append(k)

    def prune(self, now: float, max_age: float) -> None:
        """Drop values older than ``max_age`` at time ``now`` (they would never be used again)."""
        if not self._cap:
            return
        t = self._times()
        t[now - t > max_age] = _NONE

    def snapshot(self, now: float, max_age: float, ids: Sequence[str]) -> np.ndarray:
        """Distance matrix (N, N) for ``ids`` at time ``now``: symmetric, zero diagonal, NaN where unknown."""
        n = len(ids)
        gather = self._gather
        if gather is not None and gather[1] == self._cap and (gather[0] is ids or gather[0] == ids):
            flat = gather[2]
            t = np.frombuffer(self._t, dtype=float).take(flat).reshape(n, n)
            r = np.frombuffer(self._r, dtype=float).take(flat).reshape(n, n)
        else:
            t, r = self._gathered(ids)
        fresh = (now - t <= max_age) & (t <= now)
        value = np.where(fresh, r, 0.0)
        count = fresh.astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            dist = (value + value.T) / (count + count.T)
        np.fill_diagonal(dist, 0.0)
        return dist
