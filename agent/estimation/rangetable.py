"""Latest range per pair, age-limited: the distance matrix an estimation frame starts from.

Sans-IO: measurements and the current time are passed in.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Mapping, Sequence
from typing import ClassVar

import numpy as np

from protocol.types import MAX_RANGE_M, RangeMeasurement, natural_key

_NONE = -math.inf
"""Time of a directed pair with no value held."""


_COLUMNS_KEPT = 256
"""Reports whose :class:`ReportColumns` are remembered (by the identity of their measurement tuple): a few
rounds of a 32-node swarm."""

_FLAT_KEPT = 256
"""(sender, peers) combinations whose flat table positions a :class:`RangeTable` keeps (a sender's peers
change rarely: a few per node)."""

_PENDING_MAX = 256
"""Reports queued by :meth:`RangeTable.add_columns` before they are merged regardless of reads."""


class ReportColumns:
    """The measurements of one report of ``src`` as arrays, for :meth:`RangeTable.add_columns`. Immutable;
    one report's columns serve every table that records it (:meth:`of`).

    Args:
        src: the reporting node (the initiator of every measurement).
        measurements: items with ``peer``, ``range_m`` and ``t`` (:class:`protocol.messages.Measurement`).
    """

    __slots__ = ("clean", "items", "peers", "r", "src", "t", "t_max", "t_min")

    _kept: ClassVar[dict[int, tuple[tuple, str, ReportColumns]]] = {}

    def __init__(self, src: str, measurements: Iterable) -> None:
        self.src = src
        self.items: tuple = tuple(measurements)
        """The measurements as given."""
        self.peers: tuple[str, ...] = tuple(m.peer for m in self.items)
        """Peer of each measurement."""
        self.t = np.array([m.t for m in self.items], dtype=float)
        """Time of each measurement (s)."""
        self.r = np.array([m.range_m for m in self.items], dtype=float)
        """Range of each measurement (m)."""
        self.t.flags.writeable = self.r.flags.writeable = False
        finite = bool(np.isfinite(self.t).all()) and len(self.items) > 0
        self.t_min = float(self.t.min()) if finite else math.nan
        """Earliest measurement time (NaN when a time is not finite or there is none)."""
        self.t_max = float(self.t.max()) if finite else math.nan
        """Latest measurement time (NaN likewise)."""
        self.clean = (
            finite
            and bool(((self.r >= 0.0) & (self.r <= MAX_RANGE_M)).all())
            and src not in self.peers
            and len(set(self.peers)) == len(self.peers)
        )
        """Every range is in bounds, no peer is ``src`` and none repeats: when all times are in the window,
        every measurement is recorded."""

    @classmethod
    def of(cls, src: str, measurements: tuple) -> ReportColumns:
        """The columns of ``measurements`` (a tuple), built once per tuple object: the agents of one process
        that share decoded messages (:class:`protocol.codec.DecodeMemo`) share their columns too."""
        kept = cls._kept
        found = kept.get(id(measurements))
        if found is not None and found[0] is measurements and found[1] == src:
            return found[2]
        columns = cls(src, measurements)
        if len(kept) >= _COLUMNS_KEPT:
            del kept[next(iter(kept))]
        kept[id(measurements)] = (measurements, src, columns)
        return columns


class RangeTable:
    """Latest measured range per directed pair, combined per unordered pair when a frame is taken.

    Both directions of a pair measure the same distance. :meth:`snapshot` averages the latest value of each
    direction that is no older than ``max_age`` (one value when only one direction is fresh); pairs with no
    fresh value are NaN. A measurement older than the one held for its direction is ignored, so small
    reordering of the input is harmless.

    The values are held in two square tables (time and range per directed pair, a row and a column per
    node) stored flat in :class:`array.array` buffers: recording a measurement costs two item accesses, and
    a frame's matrix is taken with a few array operations on views of the buffers, without copying them.
    Whole reports given as :class:`ReportColumns` (:meth:`add_columns`) are queued and merged at the next
    read or write, all at once: an agent records about as many reports per frame as there are nodes.
    """

    def __init__(self, heights: Mapping[str, float] | None = None) -> None:
        self._heights = {node: float(h) for node, h in (heights or {}).items() if float(h) != 0.0}
        """Antenna height of each node not at 0, metres: what :meth:`snapshot` and :meth:`latest` give is
        projected onto the plane (:func:`project_to_plane`)."""
        self._index: dict[str, int] = {}
        self._free: list[int] = []
        self._cap = 0
        self._t = array("d")
        self._r = array("d")
        self._ordered: tuple[str, ...] | None = None
        self._gather: tuple[tuple[str, ...], int, np.ndarray] | None = None
        self._flat: dict[tuple[str, tuple[str, ...], bool], np.ndarray] = {}
        self._pending: list[tuple[np.ndarray, ReportColumns]] = []
        self.rejected = 0
        """Measurements refused by :meth:`add` (non-finite, negative or absurd, or a node to itself)."""

    def __len__(self) -> int:
        """Directed pairs with a value held."""
        self._merge()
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
        if self._pending:
            self._merge()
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
        if self._pending:
            self._merge()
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

    def add_columns(
        self, columns: ReportColumns, oldest: float, newest: float, unordered: bool = False
    ) -> tuple[Sequence[str], int]:
        """:meth:`add_report` of a report given as :class:`ReportColumns`, with the same result and the same
        values held at every read. A clean report of known nodes stamped within the window is queued and
        merged with the others queued, by array operations, at the next read or write of the table (the
        latest time per pair wins, the later report on equal times, as one by one); anything else is
        recorded one by one at once.
        """
        if columns.clean and oldest <= columns.t_min and columns.t_max <= newest:
            flat = self._flat_positions(columns, unordered)
            if flat is not None:
                self._pending.append((flat, columns))
                if len(self._pending) >= _PENDING_MAX:
                    self._merge()
                return columns.peers, 0
        return self.add_report(columns.src, columns.items, oldest, newest, unordered)

    def _flat_positions(self, columns: ReportColumns, unordered: bool) -> np.ndarray | None:
        """Flat table positions of the pairs (src, peer) of ``columns`` (each pair's nodes in sorted order
        with ``unordered``), kept per sender and peers until a node comes or goes; None when a node is new."""
        key = (columns.src, columns.peers, unordered)
        flat = self._flat.get(key)
        if flat is not None:
            return flat
        index = self._index
        i = index.get(columns.src)
        rows = [index.get(p) for p in columns.peers]
        if i is None or None in rows:
            return None
        at = np.asarray(rows, dtype=np.intp)
        flat = i * self._cap + at
        if unordered:
            lower = np.array([p < columns.src for p in columns.peers], dtype=bool)
            flat = np.where(lower, at * self._cap + i, flat)
        flat.flags.writeable = False
        if len(self._flat) >= _FLAT_KEPT:
            self._flat.clear()
        self._flat[key] = flat
        return flat

    def _merge(self) -> None:
        """Record the queued reports: per pair the latest time wins, on equal times the later report."""
        pending = self._pending
        if not pending:
            return
        self._pending = []
        if len(pending) == 1:
            flat, columns = pending[0]
            t, r = columns.t, columns.r
        else:
            flat = np.concatenate([f for f, _ in pending])
            t = np.concatenate([c.t for _, c in pending])
            r = np.concatenate([c.r for _, c in pending])
            # a stable sort by pair, then time: the last of each pair's run is its latest, later report
            order = np.lexsort((t, flat))
            flat, t, r = flat[order], t[order], r[order]
            last = np.empty(len(flat), dtype=bool)
            np.not_equal(flat[1:], flat[:-1], out=last[:-1])
            last[-1] = True
            flat, t, r = flat[last], t[last], r[last]
        times = np.frombuffer(self._t, dtype=float)
        newer = t >= times[flat]
        if not newer.all():
            flat, t, r = flat[newer], t[newer], r[newer]
        times[flat] = t
        np.frombuffer(self._r, dtype=float)[flat] = r

    def _slot(self, node: str) -> int:
        """A row and column for a new node: a forgotten node's, or a new one (the tables grow by doubling)."""
        if self._free:
            k = self._free.pop()
        else:
            k = len(self._index)
            if k >= self._cap:
                self._resize(max(8, 2 * self._cap))
        self._index[node] = k
        self._moved()
        return k

    def _moved(self) -> None:
        """A node came or went: forget what was derived from the node order and the flat positions (the
        queued reports are merged before: every change of nodes goes through :meth:`add_range`,
        :meth:`add_report` or :meth:`forget`)."""
        self._ordered = self._gather = None
        self._flat.clear()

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
        self._merge()
        k = self._index.pop(node, None)
        if k is None:
            return
        self._moved()
        t = self._times()
        t[k, :] = _NONE
        t[:, k] = _NONE
        del t
        self._free.append(k)

    def prune(self, now: float, max_age: float) -> None:
        """Drop values older than ``max_age`` at time ``now`` (they would never be used again)."""
        if not self._cap:
            return
        self._merge()
        t = self._times()
        t[now - t > max_age] = _NONE

    def snapshot(self, now: float, max_age: float, ids: Sequence[str]) -> np.ndarray:
        """Distance matrix (N, N) for ``ids`` at time ``now``: symmetric, zero diagonal, NaN where unknown."""
        self._merge()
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
        return project_to_plane(dist, self._height_column(ids)) if self._heights else dist

    def latest(self, now: float, max_age: float, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """The newest measurement of each pair of ``ids`` at ``now``, whichever node initiated it.

        Returns:
            ``(ranges, times)``: symmetric (N, N) matrices, NaN where no measurement of the pair is at most
            ``max_age`` old; the diagonal is NaN. Unlike :meth:`snapshot`, which averages both directions,
            each value is one measurement, stamped with its own time, so a change of the ranges shows in a
            pair's value at the first measurement after it.
        """
        self._merge()
        t, r = self._gathered(ids)
        fresh = (now - t <= max_age) & (t <= now)
        t = np.where(fresh, t, -np.inf)
        forward = t >= t.T
        times = np.where(forward, t, t.T)
        ranges = np.where(forward, r, r.T)
        held = np.isfinite(times)
        ranges = np.where(held, ranges, np.nan)
        if self._heights:
            ranges = project_to_plane(ranges, self._height_column(ids))
        return ranges, np.where(held, times, np.nan)

    def _height_column(self, ids: Sequence[str]) -> np.ndarray:
        return np.array([self._heights.get(node, 0.0) for node in ids])


def project_to_plane(ranges: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """Ranges between antennas at ``heights`` (N,) metres, projected onto the plane: ``sqrt(r^2 - dh^2)``
    for each pair (0 where the range is shorter than the height difference, as noise can make it), NaN
    kept. A new (N, N) array."""
    dh = heights[:, None] - heights[None, :]
    return np.sqrt(np.maximum(ranges * ranges - dh * dh, 0.0))  # (the maximum keeps NaN)
