"""Offline replay of a range log: frames at a fixed period, estimated as an agent would, written as JSONL."""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from protocol.logs import BadRow, FrameRecord, RangeLog
from protocol.types import RangeMeasurement

from .tracker import FrameConfig, FrameEstimator, to_record


@dataclass
class ReplaySummary:
    """What a replay did."""

    source: str
    frames: int = 0
    nodes: tuple[str, ...] = ()
    exclusions: Counter = field(default_factory=Counter)
    """Frames in which each node was excluded."""
    links: Counter = field(default_factory=Counter)
    """Frames in which each link was reported anomalous."""
    bad_rows: dict[BadRow, int] = field(default_factory=dict)
    unplaced: int = 0
    """Node-frames in which a node could not be placed."""
    offset: float | None = None
    """Range offset of the last frame."""
    max_age_s: float | None = None
    """How long a pair's range was used (:attr:`FrameConfig.max_age_s`)."""
    pair_interval_s: float | None = None
    """The log's median time between two ranges of one pair (:func:`median_pair_interval`), where it
    matters (:meth:`look_at_rate`)."""

    def add(self, record: FrameRecord) -> None:
        """Count one frame."""
        self.frames += 1
        self.exclusions.update(record.excluded)
        self.links.update(tuple(link) for link in record.links)
        self.unplaced += sum(1 for node in self.nodes if node not in record.positions)
        self.offset = record.offset

    def look_at_rate(self, measurements: Sequence[RangeMeasurement]) -> None:
        """Take the log's median pair interval (:attr:`pair_interval_s`) when most node-frames stayed
        unplaced, for :meth:`format` to say whether ``--max-age`` is why (a pass over the log: only then)."""
        if self.unplaced_share > UNPLACED_HINT:
            self.pair_interval_s = median_pair_interval(measurements)

    @property
    def unplaced_share(self) -> float:
        """Unplaced node-frames, as a share of all (0 before any frame)."""
        slots = self.frames * len(self.nodes)
        return self.unplaced / slots if slots else 0.0

    def format(self) -> str:
        """A readable summary."""
        from protocol.logs import format_bad_rows

        lines = [
            f"{self.source}: {self.frames} frames, {len(self.nodes)} nodes ({', '.join(self.nodes)})",
            "exclusions per node: "
            + (", ".join(f"{n}: {c}" for n, c in sorted(self.exclusions.items())) or "none"),
        ]
        if self.links:
            top = ", ".join(f"{a}-{b}: {c}" for (a, b), c in self.links.most_common(5))
            lines.append(f"anomalous links (top 5): {top}")
        share = self.unplaced_share
        lines.append(
            f"unplaced node-frames: {self.unplaced}" + (f" ({100 * share:.0f} %)" if self.frames else "")
        )
        interval, age = self.pair_interval_s, self.max_age_s
        if interval is not None and age is not None and interval > age:
            lines.append(
                f"  a pair's range is used for {age:g} s (--max-age) and this log ranges a pair every "
                f"{interval:.2g} s (median): --max-age {math.ceil(2 * interval)} keeps most pairs in a frame "
                "(ranges that old lag robots that move)"
            )
        if self.offset is not None:
            lines.append(f"range offset: {self.offset:+.3f} m")
        lines.append(f"bad rows: {format_bad_rows(self.bad_rows) if self.bad_rows else 'none'}")
        return "\n".join(lines)


UNPLACED_HINT = 0.2
"""Share of unplaced node-frames above which :meth:`ReplaySummary.format` says that the log ranges its
pairs more rarely than ranges are used for."""


def median_pair_interval(measurements: Sequence[RangeMeasurement]) -> float | None:
    """Median seconds between consecutive ranges of one pair (either direction), over the pairs measured
    more than once; None if none was."""
    times: dict[frozenset[str], list[float]] = defaultdict(list)
    for m in measurements:
        times[frozenset((m.src, m.dst))].append(m.t)
    gaps = [np.diff(np.sort(np.array(ts))) for ts in times.values() if len(ts) > 1]
    if not gaps:
        return None
    return float(np.median(np.concatenate(gaps)))


def replay(
    log: RangeLog,
    config: FrameConfig = FrameConfig(),  # noqa: B008 (frozen value)
    progress: Callable[[int, int], None] | None = None,
) -> Iterator[FrameRecord]:
    """Estimate frames over a range log; yields one :class:`FrameRecord` per frame.

    Frames end at ``t0 + k * period`` for k = 1, 2, ... up to the last measurement; each uses, per pair,
    the latest range no older than ``max_age``. Every node of the log is estimated in every frame.
    ``progress(done, total)`` is called after each frame.
    """
    measurements = log.measurements
    if not measurements:
        return
    ids = log.ids
    t0 = measurements[0].t
    t_end = measurements[-1].t
    period = config.period_s
    total = max(1, int((t_end - t0) / period + 1e-9))
    engine = FrameEstimator(config)
    cursor = 0
    for k in range(1, total + 1):
        now = t0 + k * period
        start = cursor
        while cursor < len(measurements) and measurements[cursor].t <= now:
            cursor += 1
        engine.add(measurements[start:cursor])
        yield to_record(now, engine.frame(now, ids))
        if progress is not None:
            progress(k, total)
