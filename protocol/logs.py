"""Reading and writing the interchange files of ``docs/formats.md``.

- Range logs (``ranges.csv``): :func:`read_range_log`, :func:`read_range_rows`, :func:`write_range_log`, and
  ROS 2 / ROS 1 bags with :func:`read_rosbag_ranges` (rosbag2 directories, ``.db3`` and ``.mcap`` storage
  files, also a single MCAP file without ``metadata.yaml`` such as ``--record FILE.mcap`` writes, whose
  message definitions are read from the file); :func:`read_ranges` picks the reader from the path.
- Ground truth (``truth.csv``): :func:`read_truth`, :func:`write_truth`, :class:`Truth`; bags with
  :func:`read_rosbag_truth`.
- Fault labels (``labels.csv``): :func:`read_labels`, :func:`write_labels`, :class:`Labels`.
- Estimates (``frames.jsonl``): :class:`FrameRecord`, :class:`FrameWriter`, :func:`read_frames`.

Readers never abort on a bad row: they skip it and count it by :class:`BadRow` reason. They raise
:class:`LogError` only when the file cannot be opened, its header lacks a required column, or nothing valid
was read; the message names the file and the problem.
"""

from __future__ import annotations

import contextlib
import csv
import enum
import functools
import json
import math
import re
import sys
from bisect import bisect_left, bisect_right
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from itertools import pairwise
from operator import attrgetter
from os import PathLike
from pathlib import Path
from typing import IO, Any, TextIO

import numpy as np

from protocol.errors import ProtocolError
from protocol.types import MAX_RANGE_M, RangeMeasurement, is_valid_node_id, natural_key

__all__ = [
    "BAG_SUFFIXES",
    "DEFAULT_POSE_TOPIC",
    "DEFAULT_RANGE_TOPIC",
    "DUPLICATE_WINDOW_S",
    "TRUTH_TOLERANCE_S",
    "BadRow",
    "FrameList",
    "FrameRecord",
    "FrameWriter",
    "Labels",
    "LogError",
    "RangeLog",
    "RecordError",
    "Track",
    "Truth",
    "drop_reverse_duplicates",
    "format_bad_rows",
    "natural_key",
    "read_frames",
    "read_labels",
    "read_range_log",
    "read_range_rows",
    "read_ranges",
    "read_rosbag_ranges",
    "read_rosbag_truth",
    "read_truth",
    "write_frames",
    "write_labels",
    "write_range_log",
    "write_truth",
]

PathArg = str | PathLike[str]
"""A file-system path as accepted by the readers and writers."""

DEFAULT_RANGE_TOPIC = r"^/uwb/tof/n_(?P<src>[^/]+)/n_(?P<dst>[^/]+)/distance$"
"""Range topics of the TIERS UWB dataset; named groups ``src`` and ``dst`` give the node ids."""

DEFAULT_POSE_TOPIC = r"^/vrpn_client_node/turtlebot(?P<node>[^/]+)/pose$"
"""Motion-capture pose topics of the TIERS UWB dataset; named group ``node`` gives the node id."""

DUPLICATE_WINDOW_S = 0.005
"""A reverse-direction bag message within this many seconds of a forward message with the same range is a
duplicate of it (the TIERS bags publish each result on both ``n_A/n_B`` and ``n_B/n_A``, ~40 µs apart)."""

TRUTH_TOLERANCE_S = 0.5
"""Default time a node's ground truth is held before its first and after its last sample."""

BAG_SUFFIXES = (".db3", ".mcap", ".bag")
"""File suffixes that :func:`read_ranges` treats as bags (directories are bags too)."""

_RANGE_COLUMNS = ("t", "src", "dst", "range_m")
_TRUTH_COLUMNS = ("t", "node", "x", "y")
_LABEL_COLUMNS = ("t", "faulty_nodes")
_LABEL_SEPARATOR = ";"


# ---------------------------------------------------------------------------------------------------------
# Errors and bad-row accounting


class LogError(ProtocolError):
    """An interchange file could not be used: unreadable, a required column missing, or nothing valid in it.

    The message always names the file (and the line, for a bad record).
    """

    def __init__(self, message: str) -> None:
        ValueError.__init__(self, message)
        self.reason = None
        self.path = ""
        self.detail = message


class RecordError(LogError):
    """One record (a ``frames.jsonl`` object) is invalid; :attr:`reason` says why."""

    def __init__(self, message: str, reason: BadRow) -> None:
        super().__init__(message)
        self.reason = reason
        """Why the record was rejected."""


@enum.unique
class BadRow(enum.Enum):
    """Why a row (CSV line, bag message or JSON line) was skipped; the value is its label in summaries."""

    UNPARSEABLE = "unparseable"
    """The line is not valid CSV/JSON, a numeric field is not a number, or a bag message does not decode."""
    MISSING_FIELD = "missing field"
    """The row is shorter than the header, or a required field (or JSON key) is empty or absent."""
    NON_FINITE = "non-finite"
    """A range, coordinate, score or bias is NaN or infinite."""
    NEGATIVE_RANGE = "negative range"
    """A range below zero."""
    ABSURD_RANGE = "absurd range"
    """A range above :data:`protocol.types.MAX_RANGE_M`."""
    SELF_RANGE = "self range"
    """A range from a node to itself (``src == dst``)."""
    BAD_ID = "bad id"
    """A node id that does not match ``[A-Za-z0-9_.-]{1,32}``."""
    BAD_TIME = "bad time"
    """A time that is NaN or infinite."""
    WRONG_TYPE = "wrong type"
    """A JSON value of the wrong type or shape (e.g. a position that is not a list of 2 or 3 numbers)."""


def format_bad_rows(bad: Mapping[BadRow, int]) -> str:
    """Readable counts, e.g. ``"12 non-finite, 3 bad id"`` (declaration order; ``"none"`` when empty)."""
    parts = [f"{bad[reason]} {reason.value}" for reason in BadRow if bad.get(reason, 0)]
    return ", ".join(parts) if parts else "none"


def _freeze_counts(counts: Mapping[BadRow, int]) -> dict[BadRow, int]:
    """Non-zero counts in :class:`BadRow` declaration order."""
    return {reason: counts[reason] for reason in BadRow if counts.get(reason, 0)}


def _nothing_valid(
    source: str, what: str, n_rows: int, bad: Mapping[BadRow, int], first_bad: int
) -> LogError:
    if n_rows == 0:
        return LogError(f"{source}: no {what} (the file has no rows after the header)")
    total = sum(bad.values())
    return LogError(
        f"{source}: no valid {what} ({total} bad: {format_bad_rows(bad)}; first bad row at line {first_bad})"
    )


# ---------------------------------------------------------------------------------------------------------
# Node ids


def _sorted_ids(ids: Iterable[str]) -> tuple[str, ...]:
    return tuple(sorted(set(ids), key=natural_key))


def _ordered_pair(a: str, b: str) -> tuple[str, str]:
    return (a, b) if natural_key(a) <= natural_key(b) else (b, a)


# ---------------------------------------------------------------------------------------------------------
# CSV plumbing


def _open_text(path: PathArg, source: str) -> IO[str]:
    try:
        return open(path, encoding="utf-8-sig", errors="replace", newline="")
    except OSError as exc:
        raise LogError(f"{source}: cannot open ({exc.strerror or exc})") from exc


def _prepare_writer_path(path: PathArg) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _csv_lines(lines: Iterable[str] | str) -> Iterator[tuple[int, list[str] | None]]:
    """(line number, fields) of every non-blank line; fields is ``None`` for a line the CSV parser rejects.

    A leading byte-order mark is dropped. Quoted fields may not span lines.
    """
    if isinstance(lines, str):
        lines = lines.splitlines()
    for lineno, raw in enumerate(lines, 1):
        line = raw[1:] if lineno == 1 and raw.startswith("\ufeff") else raw
        line = line.rstrip("\r\n")
        if not line.strip():
            continue
        if '"' in line:
            try:
                fields = next(csv.reader((line,)), [])
            except csv.Error:
                yield lineno, None
                continue
        else:
            fields = line.split(",")
        yield lineno, fields


def _read_header(
    rows: Iterator[tuple[int, list[str] | None]],
    required: Sequence[str],
    source: str,
) -> dict[str, int]:
    """Column name (lower case, stripped) -> index, checking the required columns are there."""
    first = next(rows, None)
    if first is None:
        raise LogError(f"{source}: empty file (expected a header line {','.join(required)})")
    lineno, fields = first
    if fields is None:
        raise LogError(f"{source}: line {lineno}: header is not valid CSV")
    columns: dict[str, int] = {}
    for index, name in enumerate(fields):
        columns.setdefault(name.strip().lower(), index)
    missing = [name for name in required if name not in columns]
    if missing:
        header = ",".join(f.strip() for f in fields)
        plural = "s" if len(missing) > 1 else ""
        raise LogError(f"{source}: missing column{plural} {', '.join(missing)} (header: {header})")
    return columns


def _fmt_float(value: float, decimals: int) -> str:
    """Fixed-point with trailing zeros removed: ``3.18``, ``0``, ``nan``."""
    text = f"{value:.{decimals}f}"
    if "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if text == "-0" else text


# ---------------------------------------------------------------------------------------------------------
# Range logs


def _range_problem(t: float, src: str, dst: str, range_m: float) -> BadRow | None:
    """The first reason the values cannot be a range measurement, or ``None`` when they can."""
    if not math.isfinite(t):
        return BadRow.BAD_TIME
    if not (is_valid_node_id(src) and is_valid_node_id(dst)):
        return BadRow.BAD_ID
    if src == dst:
        return BadRow.SELF_RANGE
    if not math.isfinite(range_m):
        return BadRow.NON_FINITE
    if range_m < 0.0:
        return BadRow.NEGATIVE_RANGE
    if range_m > MAX_RANGE_M:
        return BadRow.ABSURD_RANGE
    return None


@dataclass(frozen=True)
class RangeLog:
    """The valid range measurements of one log, with the count of what was skipped."""

    measurements: tuple[RangeMeasurement, ...]
    """Valid measurements sorted by time (stable: equal times keep file order)."""
    bad: Mapping[BadRow, int] = field(default_factory=dict)
    """Number of skipped rows per reason (only non-zero reasons are present)."""
    source: str = ""
    """The path read, or a description such as ``"<stdin>"``."""
    duplicates: int = 0
    """Bag messages dropped as reverse-direction duplicates of a kept message (not counted in :attr:`bad`)."""

    def __post_init__(self) -> None:
        ms = tuple(self.measurements)
        if any(b.t < a.t for a, b in pairwise(ms)):
            ms = tuple(sorted(ms, key=attrgetter("t")))
        object.__setattr__(self, "measurements", ms)

    def __len__(self) -> int:
        return len(self.measurements)

    @cached_property
    def ids(self) -> tuple[str, ...]:
        """Every node id that appears as ``src`` or ``dst``, in natural order (``"2"`` before ``"10"``)."""
        return _sorted_ids(x for m in self.measurements for x in (m.src, m.dst))

    @cached_property
    def pairs(self) -> tuple[tuple[str, str], ...]:
        """Every unordered pair that was measured, each as ``(a, b)`` with ``a`` first in natural order."""
        pairs = {_ordered_pair(m.src, m.dst) for m in self.measurements}
        return tuple(sorted(pairs, key=lambda p: (natural_key(p[0]), natural_key(p[1]))))

    @property
    def n_bad(self) -> int:
        """Total number of skipped rows."""
        return sum(self.bad.values())

    @property
    def t_span(self) -> tuple[float, float]:
        """Time of the first and the last measurement (``(nan, nan)`` when empty)."""
        if not self.measurements:
            return (math.nan, math.nan)
        return (self.measurements[0].t, self.measurements[-1].t)

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Columns ``(t, i, j, range_m)``, each of shape (n,): ``i``/``j`` index :attr:`ids` (src, dst)."""
        index = {node: k for k, node in enumerate(self.ids)}
        n = len(self.measurements)
        t = np.fromiter((m.t for m in self.measurements), dtype=float, count=n)
        i = np.fromiter((index[m.src] for m in self.measurements), dtype=np.intp, count=n)
        j = np.fromiter((index[m.dst] for m in self.measurements), dtype=np.intp, count=n)
        r = np.fromiter((m.range_m for m in self.measurements), dtype=float, count=n)
        return t, i, j, r

    def summary(self) -> str:
        """One line, e.g. ``"ranges.csv: 8007 ranges, 28 pairs of 8 nodes over 34.2 s; bad rows: none"``."""
        t0, t1 = self.t_span
        text = (
            f"{self.source}: {len(self)} ranges, {len(self.pairs)} pairs of {len(self.ids)} nodes "
            f"over {t1 - t0:.1f} s; bad rows: {format_bad_rows(self.bad)}"
        )
        if self.duplicates:
            text += f"; {self.duplicates} duplicates dropped"
        return text


def read_range_rows(lines: Iterable[str] | str, source: str) -> RangeLog:
    """Parse a range log (``docs/formats.md``) from text lines.

    Args:
        lines: the lines of the file, with or without line endings (a single string is split into lines).
        source: what to call the input in messages (a path, ``"<stdin>"``).

    Columns may come in any order; extra columns are ignored; a byte-order mark and blank lines are
    tolerated. Bad rows are skipped and counted in :attr:`RangeLog.bad`.

    Raises:
        LogError: no header, a required column missing, or no valid row.
    """
    rows = _csv_lines(lines)
    columns = _read_header(rows, _RANGE_COLUMNS, source)
    it, isrc, idst, ir = (columns[name] for name in _RANGE_COLUMNS)
    need = max(it, isrc, idst, ir) + 1
    bad: Counter[BadRow] = Counter()
    first_bad = 0
    out: list[RangeMeasurement] = []
    n_rows = 0
    for lineno, fields in rows:
        n_rows += 1
        reason: BadRow | None
        if fields is None:
            reason = BadRow.UNPARSEABLE
        elif len(fields) < need:
            reason = BadRow.MISSING_FIELD
        else:
            t_text, src, dst, r_text = (
                fields[it].strip(),
                fields[isrc].strip(),
                fields[idst].strip(),
                fields[ir].strip(),
            )
            if not (t_text and src and dst and r_text):
                reason = BadRow.MISSING_FIELD
            else:
                try:
                    t = float(t_text)
                    range_m = float(r_text)
                except ValueError:
                    reason = BadRow.UNPARSEABLE
                else:
                    reason = _range_problem(t, src, dst, range_m)
                    if reason is None:
                        out.append(RangeMeasurement(t, src, dst, range_m))
                        continue
        bad[reason] += 1
        first_bad = first_bad or lineno
    if not out:
        raise _nothing_valid(source, "range rows", n_rows, bad, first_bad)
    out.sort(key=attrgetter("t"))
    return RangeLog(tuple(out), _freeze_counts(bad), source)


def read_range_log(path: PathArg) -> RangeLog:
    """Read a ``ranges.csv`` file (see :func:`read_range_rows`).

    Raises:
        LogError: the file cannot be opened, a required column is missing, or no row is valid.
    """
    source = str(path)
    with _open_text(path, source) as stream:
        return read_range_rows(stream, source)


def write_range_log(path: PathArg, measurements: Iterable[RangeMeasurement]) -> None:
    """Write ``t,src,dst,range_m`` rows in the given order (parent directories are created).

    Times are written exactly (shortest round-trip form), ranges to 1e-6 m. Values are written as given, so a
    non-finite range becomes ``nan``/``inf`` and is counted as bad by the reader.
    """
    out = _prepare_writer_path(path)
    with out.open("w", encoding="utf-8", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(_RANGE_COLUMNS)
        writer.writerows((repr(float(m.t)), m.src, m.dst, _fmt_float(m.range_m, 6)) for m in measurements)


# ---------------------------------------------------------------------------------------------------------
# Bags


@functools.lru_cache(maxsize=1)
def _foxy_typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_FOXY)


@contextlib.contextmanager
def _open_bag(path: PathArg, source: str) -> Iterator[Any]:
    from rosbags.highlevel import AnyReader, AnyReaderError

    try:
        reader = AnyReader([Path(path)], default_typestore=_foxy_typestore())
        reader.open()
    except FileNotFoundError as exc:
        raise LogError(f"{source}: no such bag") from exc
    except (AnyReaderError, OSError, ValueError) as exc:
        raise LogError(f"{source}: cannot open bag ({exc})") from exc
    try:
        yield reader
    finally:
        reader.close()


def _compile_topic_pattern(pattern: str, groups: Sequence[str], source: str) -> re.Pattern[str]:
    try:
        compiled = re.compile(pattern)
    except re.error as exc:
        raise LogError(f"{source}: topic pattern {pattern!r} is not a valid regex ({exc})") from exc
    missing = [g for g in groups if g not in compiled.groupindex]
    if missing:
        raise LogError(f"{source}: topic pattern {pattern!r} lacks the named group(s) {', '.join(missing)}")
    return compiled


def _stamp_seconds(msg: Any) -> float:
    stamp = msg.header.stamp
    return stamp.sec + stamp.nanosec * 1e-9


def _as_float32_decimal(value: float) -> float:
    """A float32 value as the shortest decimal that rounds to it (3.180000066757202 -> 3.18)."""
    if math.isfinite(value) and float(np.float32(value)) == value:
        return float(str(np.float32(value)))
    return value


def _matching_connections(
    reader: Any, pattern: re.Pattern[str], groups: Sequence[str], bad: Counter[BadRow], source: str
) -> dict[int, tuple[Any, tuple[str, ...]]]:
    """Connection id -> (connection, ids from the named groups) for topics that match and have valid ids.

    Messages on topics whose ids are invalid (or equal, for two groups) are counted as bad.
    """
    chosen: dict[int, tuple[Any, tuple[str, ...]]] = {}
    for conn in reader.connections:
        match = pattern.search(conn.topic)
        if match is None:
            continue
        ids = tuple(match[g] for g in groups)
        if not all(is_valid_node_id(x) for x in ids):
            bad[BadRow.BAD_ID] += conn.msgcount
        elif len(ids) == 2 and ids[0] == ids[1]:
            bad[BadRow.SELF_RANGE] += conn.msgcount
        else:
            chosen[conn.id] = (conn, ids)
    if not chosen and not bad:
        topics = sorted({c.topic for c in reader.connections})
        shown = ", ".join(topics[:8]) + (", ..." if len(topics) > 8 else "")
        raise LogError(f"{source}: no topic matches {pattern.pattern!r} (topics: {shown or 'none'})")
    return chosen


def drop_reverse_duplicates(
    measurements: Iterable[RangeMeasurement], window_s: float = DUPLICATE_WINDOW_S
) -> tuple[list[RangeMeasurement], int]:
    """Drop reverse-direction copies of forward measurements.

    For each unordered pair, the forward direction is ``src`` before ``dst`` in natural order. A reverse
    measurement (``dst -> src``) is a duplicate when a forward measurement of the same pair has the same range
    and a time within ``window_s``; each forward measurement absorbs at most one duplicate. Reverse
    measurements without such a twin are kept, as are pairs measured in one direction only.

    Returns:
        The kept measurements in input order, and the number dropped.
    """
    items = list(measurements)
    forward: dict[tuple[str, str], list[tuple[float, int]]] = {}
    for index, m in enumerate(items):
        if _ordered_pair(m.src, m.dst) == (m.src, m.dst):
            forward.setdefault((m.src, m.dst), []).append((m.t, index))
    for entries in forward.values():
        entries.sort()
    times = {pair: [t for t, _ in entries] for pair, entries in forward.items()}
    used: set[int] = set()
    dropped: set[int] = set()
    for index, m in enumerate(items):
        pair = (m.dst, m.src)
        if pair not in forward or _ordered_pair(m.src, m.dst) != pair:
            continue
        entries, ts = forward[pair], times[pair]
        k = bisect_left(ts, m.t - window_s)
        while k < len(entries) and ts[k] <= m.t + window_s:
            twin = entries[k][1]
            if twin not in used and items[twin].range_m == m.range_m:
                used.add(twin)
                dropped.add(index)
                break
            k += 1
    kept = [m for index, m in enumerate(items) if index not in dropped]
    return kept, len(dropped)


def read_rosbag_ranges(
    path: PathArg,
    topic_pattern: str = DEFAULT_RANGE_TOPIC,
    *,
    keep_both_directions: bool = False,
    duplicate_window_s: float = DUPLICATE_WINDOW_S,
) -> RangeLog:
    """Read range messages (``sensor_msgs/msg/Range``-like: ``header.stamp`` and ``range``) from a bag.

    Args:
        path: a rosbag2 directory, a ``.db3``/``.mcap`` storage file, or a ROS 1 ``.bag``. Bags without
            message definitions are decoded with the ROS 2 Foxy type store.
        topic_pattern: regular expression searched in each topic name; its named groups ``src`` and ``dst``
            give the node ids.
        keep_both_directions: keep reverse-direction duplicates (see :func:`drop_reverse_duplicates`).
        duplicate_window_s: time window for recognising a duplicate.

    Times are ``header.stamp`` in seconds. The float32 ``range`` is converted to its shortest decimal form
    (the dataset's 0.01 m steps stay exact). Undecodable messages, invalid ids and invalid values are
    counted in :attr:`RangeLog.bad`.

    Raises:
        LogError: the bag cannot be opened, no topic matches, or no valid message was read.
    """
    source = str(path)
    pattern = _compile_topic_pattern(topic_pattern, ("src", "dst"), source)
    bad: Counter[BadRow] = Counter()
    out: list[RangeMeasurement] = []
    with _open_bag(path, source) as reader:
        chosen = _matching_connections(reader, pattern, ("src", "dst"), bad, source)
        connections = [conn for conn, _ in chosen.values()]
        for conn, _, raw in reader.messages(connections=connections) if connections else ():
            src, dst = chosen[conn.id][1]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                t = _stamp_seconds(msg)
                range_m = _as_float32_decimal(float(msg.range))
            except Exception:  # the decoder raises many exception types on corrupt data
                bad[BadRow.UNPARSEABLE] += 1
                continue
            reason = _range_problem(t, src, dst, range_m)
            if reason is None:
                out.append(RangeMeasurement(t, src, dst, range_m))
            else:
                bad[reason] += 1
    duplicates = 0
    if not keep_both_directions:
        out, duplicates = drop_reverse_duplicates(out, duplicate_window_s)
    if not out:
        raise LogError(f"{source}: no valid range messages ({sum(bad.values())} bad: {format_bad_rows(bad)})")
    out.sort(key=attrgetter("t"))
    return RangeLog(tuple(out), _freeze_counts(bad), source, duplicates)


def read_ranges(
    path: PathArg,
    topic_pattern: str = DEFAULT_RANGE_TOPIC,
    *,
    keep_both_directions: bool = False,
) -> RangeLog:
    """Read a range log from a bag (a directory or a ``.db3``/``.mcap``/``.bag`` file), a CSV file, or
    standard input (``"-"``)."""
    if str(path) == "-":
        return read_range_rows(sys.stdin, "<stdin>")
    p = Path(path)
    if p.is_dir() or p.suffix.lower() in BAG_SUFFIXES:
        return read_rosbag_ranges(p, topic_pattern, keep_both_directions=keep_both_directions)
    return read_range_log(p)


# ---------------------------------------------------------------------------------------------------------
# Ground truth


@dataclass(frozen=True, eq=False)
class Track:
    """Ground-truth samples of one node."""

    times: np.ndarray
    """Sample times, shape (n,), strictly increasing, n >= 1."""
    positions: np.ndarray
    """Positions, shape (n, dims)."""
    held: bool
    """True when the node has one sample or all its samples are equal: its position holds at every time."""

    def at(self, t: float, tolerance_s: float) -> np.ndarray | None:
        """Linearly interpolated position, shape (dims,), or ``None`` when ``t`` is more than ``tolerance_s``
        outside the sample span (a held track covers every time)."""
        times, positions = self.times, self.positions
        if self.held:
            return positions[0].copy()
        k = int(np.searchsorted(times, t, side="right"))
        if k == 0:
            return positions[0].copy() if t >= times[0] - tolerance_s else None
        if k == len(times):
            return positions[-1].copy() if t <= times[-1] + tolerance_s else None
        w = (t - times[k - 1]) / (times[k] - times[k - 1])
        return positions[k - 1] + w * (positions[k] - positions[k - 1])


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground-truth positions of the nodes over time."""

    ids: tuple[str, ...]
    """Nodes with ground truth, in natural order."""
    tracks: Mapping[str, Track]
    """Samples per node id."""
    dims: int = 2
    """2 for x, y; 3 when the file has a ``z`` column."""
    tolerance_s: float = TRUTH_TOLERANCE_S
    """How long a node's first and last samples are held outside its sample span."""
    bad: Mapping[BadRow, int] = field(default_factory=dict)
    """Number of skipped rows per reason."""
    source: str = ""
    """The path read, or a description."""

    @classmethod
    def from_rows(
        cls,
        rows: Iterable[Sequence[Any]],
        *,
        dims: int | None = None,
        tolerance_s: float = TRUTH_TOLERANCE_S,
        source: str = "",
    ) -> Truth:
        """Build from ``(t, node, x, y[, z])`` rows in any order.

        ``dims`` defaults to the length of the first row minus two. Rows of another length, with a
        non-finite value or an invalid id raise ``ValueError``. Of several samples of a node at one time, the
        last one counts.
        """
        per_node: dict[str, list[tuple[float, tuple[float, ...]]]] = {}
        for index, row in enumerate(rows):
            if dims is None:
                dims = len(row) - 2
                if dims not in (2, 3):
                    raise ValueError(f"truth row {index}: expected (t, node, x, y[, z]), got {tuple(row)!r}")
            if len(row) != dims + 2:
                raise ValueError(f"truth row {index}: expected {dims + 2} values, got {tuple(row)!r}")
            t, node, *coords = row
            t, coords = float(t), tuple(float(c) for c in coords)
            if not is_valid_node_id(node):
                raise ValueError(f"truth row {index}: invalid node id {node!r}")
            if not (math.isfinite(t) and all(math.isfinite(c) for c in coords)):
                raise ValueError(f"truth row {index}: non-finite value in {tuple(row)!r}")
            per_node.setdefault(node, []).append((t, coords))
        if not per_node:
            raise ValueError("truth: no rows")
        return cls._from_samples(per_node, dims or 2, tolerance_s, {}, source)

    @classmethod
    def _from_samples(
        cls,
        per_node: Mapping[str, list[tuple[float, tuple[float, ...]]]],
        dims: int,
        tolerance_s: float,
        bad: Mapping[BadRow, int],
        source: str,
    ) -> Truth:
        tracks: dict[str, Track] = {}
        for node, samples in per_node.items():
            samples = sorted(samples, key=lambda s: s[0])  # stable: the last of equal times comes last
            times = np.array([t for t, _ in samples], dtype=float)
            positions = np.array([p for _, p in samples], dtype=float).reshape(len(samples), dims)
            keep = np.append(np.diff(times) > 0.0, True)  # last sample of each distinct time
            times, positions = times[keep], positions[keep]
            held = bool(np.all(positions == positions[0]))
            times.flags.writeable = False
            positions.flags.writeable = False
            tracks[node] = Track(times, positions, held)
        ids = _sorted_ids(tracks)
        return cls(ids, {node: tracks[node] for node in ids}, dims, tolerance_s, _freeze_counts(bad), source)

    @property
    def t_span(self) -> tuple[float, float]:
        """Earliest and latest sample time over all nodes."""
        return (
            min(float(tr.times[0]) for tr in self.tracks.values()),
            max(float(tr.times[-1]) for tr in self.tracks.values()),
        )

    def _check(self, t: float, dims: int | None) -> int:
        if not math.isfinite(t):
            raise ValueError(f"truth time must be finite, got {t!r}")
        dims = self.dims if dims is None else dims
        if not 1 <= dims <= self.dims:
            raise ValueError(f"{self.source or 'truth'}: asked for {dims} dims, truth has {self.dims}")
        return dims

    def at(self, t: float, dims: int | None = None) -> dict[str, np.ndarray]:
        """Position of every node covered at ``t``, shape (dims,), keyed by id in natural order.

        ``dims`` defaults to :attr:`dims`; pass 2 to get x, y from 3-D truth. Nodes more than
        :attr:`tolerance_s` outside their sample span are omitted; held tracks are always present.
        """
        dims = self._check(t, dims)
        out: dict[str, np.ndarray] = {}
        for node, track in self.tracks.items():
            p = track.at(t, self.tolerance_s)
            if p is not None:
                out[node] = p[:dims]
        return out

    def positions_at(self, t: float, ids: Sequence[str], dims: int = 2) -> np.ndarray:
        """Positions of ``ids`` at ``t``, shape (len(ids), dims), x, y by default; a NaN row for each node
        without truth at ``t`` (unknown id or not covered)."""
        dims = self._check(t, dims)
        out = np.full((len(ids), dims), np.nan)
        for row, node in enumerate(ids):
            track = self.tracks.get(node)
            p = None if track is None else track.at(t, self.tolerance_s)
            if p is not None:
                out[row] = p[:dims]
        return out

    def rows(self) -> Iterator[tuple[Any, ...]]:
        """All samples as ``(t, node, x, y[, z])`` in time order (natural node order at equal times)."""
        samples = [
            (float(t), natural_key(node), node, tuple(float(c) for c in p))
            for node, track in self.tracks.items()
            for t, p in zip(track.times, track.positions, strict=True)
        ]
        samples.sort(key=lambda s: (s[0], s[1]))
        for t, _, node, p in samples:
            yield (t, node, *p)


def read_truth(path: PathArg, tolerance_s: float = TRUTH_TOLERANCE_S) -> Truth:
    """Read ``t,node,x,y[,z]`` (columns in any order; with a ``z`` column the truth is 3-D).

    Raises:
        LogError: the file cannot be opened, a required column is missing, or no row is valid.
    """
    source = str(path)
    with _open_text(path, source) as stream:
        rows = _csv_lines(stream)
        columns = _read_header(rows, _TRUTH_COLUMNS, source)
        names = [*_TRUTH_COLUMNS, "z"] if "z" in columns else list(_TRUTH_COLUMNS)
        index = [columns[name] for name in names]
        need = max(index) + 1
        inode = columns["node"]
        coord_index = index[2:]
        bad: Counter[BadRow] = Counter()
        first_bad = 0
        per_node: dict[str, list[tuple[float, tuple[float, ...]]]] = {}
        n_rows = 0
        for lineno, fields in rows:
            n_rows += 1
            reason: BadRow | None = None
            if fields is None:
                reason = BadRow.UNPARSEABLE
            elif len(fields) < need or not all(fields[k].strip() for k in index):
                reason = BadRow.MISSING_FIELD
            else:
                node = fields[inode].strip()
                try:
                    t = float(fields[index[0]])
                    coords = tuple(float(fields[k]) for k in coord_index)
                except ValueError:
                    reason = BadRow.UNPARSEABLE
                else:
                    if not math.isfinite(t):
                        reason = BadRow.BAD_TIME
                    elif not is_valid_node_id(node):
                        reason = BadRow.BAD_ID
                    elif not all(math.isfinite(c) for c in coords):
                        reason = BadRow.NON_FINITE
                    else:
                        per_node.setdefault(node, []).append((t, coords))
            if reason is not None:
                bad[reason] += 1
                first_bad = first_bad or lineno
    if not per_node:
        raise _nothing_valid(source, "truth rows", n_rows, bad, first_bad)
    return Truth._from_samples(per_node, len(coord_index), tolerance_s, bad, source)


def read_rosbag_truth(
    path: PathArg,
    topic_pattern: str = DEFAULT_POSE_TOPIC,
    *,
    tolerance_s: float = TRUTH_TOLERANCE_S,
) -> Truth:
    """Read 3-D ground truth from pose messages in a bag (``PoseStamped``, ``PoseWithCovarianceStamped`` or
    ``Odometry``: ``header.stamp`` and ``pose[.pose].position``).

    ``topic_pattern`` is searched in each topic name; its named group ``node`` gives the node id.

    Raises:
        LogError: the bag cannot be opened, no topic matches, or no valid message was read.
    """
    source = str(path)
    pattern = _compile_topic_pattern(topic_pattern, ("node",), source)
    bad: Counter[BadRow] = Counter()
    per_node: dict[str, list[tuple[float, tuple[float, ...]]]] = {}
    with _open_bag(path, source) as reader:
        chosen = _matching_connections(reader, pattern, ("node",), bad, source)
        connections = [conn for conn, _ in chosen.values()]
        for conn, _, raw in reader.messages(connections=connections) if connections else ():
            (node,) = chosen[conn.id][1]
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                t = _stamp_seconds(msg)
                pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                p = pose.position
                coords = (float(p.x), float(p.y), float(p.z))
            except Exception:  # the decoder raises many exception types on corrupt data
                bad[BadRow.UNPARSEABLE] += 1
                continue
            if not math.isfinite(t):
                bad[BadRow.BAD_TIME] += 1
            elif not all(math.isfinite(c) for c in coords):
                bad[BadRow.NON_FINITE] += 1
            else:
                per_node.setdefault(node, []).append((t, coords))
    if not per_node:
        raise LogError(f"{source}: no valid pose messages ({sum(bad.values())} bad: {format_bad_rows(bad)})")
    return Truth._from_samples(per_node, 3, tolerance_s, bad, source)


def write_truth(path: PathArg, rows: Iterable[Sequence[Any]] | Truth) -> None:
    """Write ``t,node,x,y`` (or ``t,node,x,y,z`` when the rows have five values) in the given order.

    Times are written exactly, coordinates to 1e-6 m.

    Raises:
        ValueError: rows of mixed or wrong length, a non-finite value, or an invalid id (nothing is written).
    """
    items = list(rows.rows()) if isinstance(rows, Truth) else [tuple(r) for r in rows]
    dims = len(items[0]) - 2 if items else 2
    lines: list[tuple[str, ...]] = []
    for index, row in enumerate(items):
        if len(row) != dims + 2 or dims not in (2, 3):
            raise ValueError(f"truth row {index}: expected (t, node, x, y[, z]) like row 0, got {row!r}")
        t, node, *coords = row
        values = (float(t), *(float(c) for c in coords))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"truth row {index}: non-finite value in {row!r}")
        if not is_valid_node_id(node):
            raise ValueError(f"truth row {index}: invalid node id {node!r}")
        lines.append((repr(values[0]), node, *(_fmt_float(c, 6) for c in values[1:])))
    out = _prepare_writer_path(path)
    with out.open("w", encoding="utf-8", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow([*_TRUTH_COLUMNS, "z"] if dims == 3 else _TRUTH_COLUMNS)
        writer.writerows(lines)


# ---------------------------------------------------------------------------------------------------------
# Labels


@dataclass(frozen=True)
class Labels:
    """Which nodes range anomalously, as a step function of time."""

    times: tuple[float, ...] = ()
    """Row times, strictly increasing."""
    faulty: tuple[frozenset[str], ...] = ()
    """The faulty set that starts at the matching time and holds until the next one."""
    bad: Mapping[BadRow, int] = field(default_factory=dict)
    """Number of skipped rows per reason."""
    source: str = ""
    """The path read, or a description."""

    def __post_init__(self) -> None:
        if len(self.times) != len(self.faulty):
            raise ValueError(f"labels: {len(self.times)} times but {len(self.faulty)} faulty sets")
        if any(b <= a for a, b in pairwise(self.times)):
            raise ValueError("labels: times must be strictly increasing (use Labels.from_rows)")

    @classmethod
    def from_rows(cls, rows: Iterable[tuple[float, Iterable[str]]], *, source: str = "") -> Labels:
        """Build from ``(t, faulty ids)`` rows in any order; of rows at the same time the last one counts.

        Raises:
            ValueError: a non-finite time or an invalid id.
        """
        items: list[tuple[float, frozenset[str]]] = []
        for index, (t, ids) in enumerate(rows):
            t = float(t)
            nodes = frozenset([ids] if isinstance(ids, str) else ids)
            if not math.isfinite(t):
                raise ValueError(f"labels row {index}: non-finite time {t!r}")
            if not all(is_valid_node_id(x) for x in nodes):
                raise ValueError(f"labels row {index}: invalid node id in {sorted(map(str, nodes))}")
            items.append((t, nodes))
        return cls._from_items(items, {}, source)

    @classmethod
    def _from_items(
        cls, items: list[tuple[float, frozenset[str]]], bad: Mapping[BadRow, int], source: str
    ) -> Labels:
        items = sorted(items, key=lambda item: item[0])
        times: list[float] = []
        faulty: list[frozenset[str]] = []
        for t, nodes in items:
            if times and times[-1] == t:
                faulty[-1] = nodes
            else:
                times.append(t)
                faulty.append(nodes)
        return cls(tuple(times), tuple(faulty), _freeze_counts(bad), source)

    def faulty_at(self, t: float) -> frozenset[str]:
        """The faulty set of the last row at or before ``t``; empty before the first row."""
        k = bisect_right(self.times, t) - 1
        return self.faulty[k] if k >= 0 else frozenset()

    @property
    def ids(self) -> tuple[str, ...]:
        """Every node that is ever labelled faulty, in natural order."""
        return _sorted_ids(x for nodes in self.faulty for x in nodes)

    def rows(self) -> Iterator[tuple[float, frozenset[str]]]:
        """``(t, faulty set)`` rows in time order."""
        return zip(self.times, self.faulty, strict=True)


def read_labels(path: PathArg) -> Labels:
    """Read ``t,faulty_nodes`` (ids separated by ``;``, empty when none; a row that ends before the
    ``faulty_nodes`` column has none). A file with only a header gives empty labels.

    Raises:
        LogError: the file cannot be opened, a required column is missing, or rows exist but none is valid.
    """
    source = str(path)
    with _open_text(path, source) as stream:
        rows = _csv_lines(stream)
        columns = _read_header(rows, _LABEL_COLUMNS, source)
        it, ifaulty = columns["t"], columns["faulty_nodes"]
        bad: Counter[BadRow] = Counter()
        first_bad = 0
        items: list[tuple[float, frozenset[str]]] = []
        n_rows = 0
        for lineno, fields in rows:
            n_rows += 1
            reason: BadRow | None = None
            if fields is None:
                reason = BadRow.UNPARSEABLE
            elif len(fields) <= it or not fields[it].strip():
                reason = BadRow.MISSING_FIELD
            else:
                text = fields[ifaulty] if ifaulty < len(fields) else ""
                nodes = frozenset(x.strip() for x in text.split(_LABEL_SEPARATOR) if x.strip())
                try:
                    t = float(fields[it])
                except ValueError:
                    reason = BadRow.UNPARSEABLE
                else:
                    if not math.isfinite(t):
                        reason = BadRow.BAD_TIME
                    elif not all(is_valid_node_id(x) for x in nodes):
                        reason = BadRow.BAD_ID
                    else:
                        items.append((t, nodes))
            if reason is not None:
                bad[reason] += 1
                first_bad = first_bad or lineno
    if n_rows and not items:
        raise _nothing_valid(source, "label rows", n_rows, bad, first_bad)
    return Labels._from_items(items, bad, source)


def write_labels(path: PathArg, rows: Iterable[tuple[float, Iterable[str]]] | Labels) -> None:
    """Write ``t,faulty_nodes`` rows in the given order, ids in natural order joined by ``;``.

    Raises:
        ValueError: a non-finite time or an invalid id (nothing is written).
    """
    items = rows.rows() if isinstance(rows, Labels) else rows
    lines: list[tuple[str, str]] = []
    for index, (t, ids) in enumerate(items):
        nodes = [ids] if isinstance(ids, str) else list(ids)
        if not math.isfinite(float(t)):
            raise ValueError(f"labels row {index}: non-finite time {t!r}")
        if not all(is_valid_node_id(x) for x in nodes):
            raise ValueError(f"labels row {index}: invalid node id in {nodes!r}")
        lines.append((repr(float(t)), _LABEL_SEPARATOR.join(_sorted_ids(nodes))))
    out = _prepare_writer_path(path)
    with out.open("w", encoding="utf-8", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(_LABEL_COLUMNS)
        writer.writerows(lines)


# ---------------------------------------------------------------------------------------------------------
# Estimates


POSITION_DECIMALS = 4
"""Positions, biases and the offset are written to 1e-4 m."""
SCORE_DIGITS = 6
"""Scores are written to this many significant digits."""
TIME_DECIMALS = 6
"""Frame times are written to 1e-6 s."""


def _finite(values: Iterable[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def _round(value: float, decimals: int) -> float:
    return round(value, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0


def _significant(value: float, digits: int) -> float:
    return float(f"{value:.{digits}g}") + 0.0


@dataclass(frozen=True)
class FrameRecord:
    """One estimation frame of ``frames.jsonl``."""

    t: float
    """End of the frame window, in the range log's time base [s]."""
    positions: Mapping[str, tuple[float, ...]]
    """Estimated (x, y[, z]) of every node, in one relative frame [m]; non-finite ones are not written."""
    excluded: tuple[str, ...] = ()
    """Nodes judged anomalous in this frame."""
    scores: Mapping[str, float] = field(default_factory=dict)
    """Anomaly score per node (higher is more suspicious); non-finite ones are not written."""
    links: tuple[tuple[str, str], ...] = ()
    """Anomalous links judged apart from node faults (optional key, written when non-empty)."""
    biases: Mapping[str, float] | None = None
    """Estimated range bias per node [m] (optional key, written when not ``None``)."""
    offset: float | None = None
    """Common range offset in use [m] (optional key, written when not ``None`` and finite)."""

    def __post_init__(self) -> None:
        # Accept arrays and other sequences; store plain floats and tuples.
        set_ = object.__setattr__
        set_(self, "t", float(self.t))
        set_(self, "positions", {str(k): tuple(float(c) for c in v) for k, v in self.positions.items()})
        set_(self, "excluded", tuple(str(x) for x in self.excluded))
        set_(self, "scores", {str(k): float(v) for k, v in self.scores.items()})
        set_(self, "links", tuple((str(a), str(b)) for a, b in self.links))
        if self.biases is not None:
            set_(self, "biases", {str(k): float(v) for k, v in self.biases.items()})
        if self.offset is not None:
            set_(self, "offset", float(self.offset))

    def to_dict(self) -> dict[str, Any]:
        """The JSON object: rounded, unplaced nodes and non-finite values dropped, optional keys if present.

        Raises:
            ValueError: :attr:`t` is not finite.
        """
        if not math.isfinite(self.t):
            raise ValueError(f"frame time must be finite, got {self.t!r}")
        d: dict[str, Any] = {
            "t": _round(self.t, TIME_DECIMALS),
            "positions": {
                node: [_round(c, POSITION_DECIMALS) for c in p]
                for node, p in self.positions.items()
                if p and _finite(p)
            },
            "excluded": list(self.excluded),
            "scores": {
                node: _significant(s, SCORE_DIGITS) for node, s in self.scores.items() if math.isfinite(s)
            },
        }
        if self.links:
            d["links"] = [[a, b] for a, b in self.links]
        if self.biases is not None:
            d["biases"] = {
                node: _round(b, POSITION_DECIMALS) for node, b in self.biases.items() if math.isfinite(b)
            }
        if self.offset is not None and math.isfinite(self.offset):
            d["offset"] = _round(self.offset, POSITION_DECIMALS)
        return d

    def to_json(self) -> str:
        """One line of JSON (no newline) with the keys of ``docs/formats.md``; never NaN or infinity."""
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_dict(cls, d: Any, where: str) -> FrameRecord:
        """Validate a decoded JSON object strictly. Unknown keys are ignored.

        Args:
            d: the decoded object.
            where: location for messages, e.g. ``"frames.jsonl:12"``.

        Raises:
            RecordError: naming ``where``, the key and the problem, with a :class:`BadRow` reason.
        """
        if not isinstance(d, dict):
            message = f"{where}: a frame must be a JSON object, got {type(d).__name__}"
            raise RecordError(message, BadRow.WRONG_TYPE)
        for key in ("t", "positions", "excluded", "scores"):
            if key not in d:
                raise RecordError(f"{where}: missing key {key!r}", BadRow.MISSING_FIELD)
        t = _json_number(d["t"], where, "t")
        if not math.isfinite(t):
            raise RecordError(f"{where}: key 't': time must be finite, got {t!r}", BadRow.BAD_TIME)
        positions = _json_id_map(d["positions"], where, "positions", _json_position)
        dims = {len(p) for p in positions.values()}
        if len(dims) > 1:
            raise RecordError(f"{where}: key 'positions': mixes 2-D and 3-D positions", BadRow.WRONG_TYPE)
        excluded = _json_ids(d["excluded"], where, "excluded")
        scores = _json_id_map(d["scores"], where, "scores", _json_finite)
        links: tuple[tuple[str, str], ...] = ()
        if "links" in d:
            links = _json_links(d["links"], where)
        biases = _json_id_map(d["biases"], where, "biases", _json_finite) if "biases" in d else None
        offset = _json_finite(d["offset"], where, "offset") if "offset" in d else None
        return cls(t, positions, excluded, scores, links, biases, offset)


def _json_number(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordError(f"{where}: key {key!r}: expected a number, got {value!r}", BadRow.WRONG_TYPE)
    return float(value)


def _json_finite(value: Any, where: str, key: str) -> float:
    number = _json_number(value, where, key)
    if not math.isfinite(number):
        raise RecordError(f"{where}: key {key!r}: non-finite value {value!r}", BadRow.NON_FINITE)
    return number


def _json_id(value: Any, where: str, key: str) -> str:
    if not is_valid_node_id(value):
        raise RecordError(f"{where}: key {key!r}: invalid node id {value!r}", BadRow.BAD_ID)
    return value


def _json_ids(value: Any, where: str, key: str) -> tuple[str, ...]:
    if not isinstance(value, list):
        message = f"{where}: key {key!r}: expected a list of node ids, got {value!r}"
        raise RecordError(message, BadRow.WRONG_TYPE)
    return tuple(_json_id(x, where, key) for x in value)


def _json_position(value: Any, where: str, key: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) not in (2, 3):
        message = f"{where}: key {key!r}: expected [x, y] or [x, y, z], got {value!r}"
        raise RecordError(message, BadRow.WRONG_TYPE)
    return tuple(_json_finite(c, where, key) for c in value)


def _json_id_map(value: Any, where: str, key: str, convert: Callable[[Any, str, str], Any]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise RecordError(f"{where}: key {key!r}: expected an object keyed by node id", BadRow.WRONG_TYPE)
    out: dict[str, Any] = {}
    for node, item in value.items():
        inner = f"{key}.{node}"
        out[_json_id(node, where, key)] = convert(item, where, inner)
    return out


def _json_links(value: Any, where: str) -> tuple[tuple[str, str], ...]:
    if not isinstance(value, list):
        raise RecordError(f"{where}: key 'links': expected a list of [id, id] pairs", BadRow.WRONG_TYPE)
    links: list[tuple[str, str]] = []
    for item in value:
        if not isinstance(item, list) or len(item) != 2:
            raise RecordError(f"{where}: key 'links': expected [id, id], got {item!r}", BadRow.WRONG_TYPE)
        a, b = (_json_id(x, where, "links") for x in item)
        if a == b:
            raise RecordError(f"{where}: key 'links': link from {a!r} to itself", BadRow.SELF_RANGE)
        links.append((a, b))
    return tuple(links)


class FrameList(list[FrameRecord]):
    """The frames read from a file, in file order, with the count of skipped lines."""

    def __init__(
        self, frames: Iterable[FrameRecord] = (), bad: Mapping[BadRow, int] | None = None, source: str = ""
    ) -> None:
        super().__init__(frames)
        self.bad: Mapping[BadRow, int] = dict(bad or {})
        """Skipped lines per reason (only with ``skip_bad=True``)."""
        self.source = source
        """The path read."""


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


def read_frames(path: PathArg, *, skip_bad: bool = False) -> FrameList:
    """Read ``frames.jsonl`` (blank lines skipped). An empty file gives no frames.

    Args:
        skip_bad: skip invalid lines and count them in :attr:`FrameList.bad` instead of raising.

    Raises:
        LogError: the file cannot be opened; an invalid line (naming ``file:line`` and the key) unless
            ``skip_bad``; with ``skip_bad``, when there are lines but none is valid.
    """
    source = str(path)
    frames: list[FrameRecord] = []
    bad: Counter[BadRow] = Counter()
    first_error: str | None = None
    with _open_text(path, source) as stream:
        for lineno, line in enumerate(stream, 1):
            if not line.strip():
                continue
            where = f"{source}:{lineno}"
            try:
                try:
                    obj = json.loads(line, parse_constant=_reject_constant)
                except ValueError as exc:
                    raise RecordError(f"{where}: not valid JSON ({exc})", BadRow.UNPARSEABLE) from exc
                frames.append(FrameRecord.from_dict(obj, where))
            except RecordError as exc:
                if not skip_bad:
                    raise
                bad[exc.reason] += 1
                first_error = first_error or str(exc)
    if bad and not frames:
        raise LogError(
            f"{source}: no valid frames ({sum(bad.values())} bad: {format_bad_rows(bad)}; "
            f"first: {first_error})"
        )
    return FrameList(frames, _freeze_counts(bad), source)


class FrameWriter:
    """Appends :class:`FrameRecord` lines to a ``frames.jsonl`` file or an open text stream.

    Use as a context manager. The file is flushed every ``flush_every`` records and on close, so a reader
    following the file sees whole lines. A stream passed in is flushed but not closed.
    """

    def __init__(self, target: PathArg | TextIO, *, flush_every: int = 20) -> None:
        if flush_every < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        self._flush_every = flush_every
        self._count = 0
        self._stream: TextIO | None
        if isinstance(target, str | PathLike):
            self._stream = _prepare_writer_path(target).open("w", encoding="utf-8", newline="\n")
            self._owned = True
        else:
            self._stream, self._owned = target, False

    @property
    def count(self) -> int:
        """Number of records written."""
        return self._count

    def write(self, record: FrameRecord) -> None:
        """Append one record as one line.

        Raises:
            ValueError: the writer is closed, or the record's time is not finite.
        """
        if self._stream is None:
            raise ValueError("FrameWriter is closed")
        self._stream.write(record.to_json() + "\n")
        self._count += 1
        if self._count % self._flush_every == 0:
            self._stream.flush()

    def close(self) -> None:
        """Flush, and close the file if this writer opened it. Closing twice is harmless."""
        if self._stream is None:
            return
        stream, self._stream = self._stream, None
        stream.flush()
        if self._owned:
            stream.close()

    def __enter__(self) -> FrameWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def write_frames(path: PathArg, records: Iterable[FrameRecord]) -> int:
    """Write all ``records`` to ``path`` (replacing it); returns how many were written."""
    with FrameWriter(path) as writer:
        for record in records:
            writer.write(record)
        return writer.count
