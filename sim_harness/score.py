"""Scoring of estimation frames against ground truth and fault labels.

The library call is :func:`score_frames` (frames, truth, labels and the range noise in, a :class:`Score`
out); :func:`score_run` reads a run directory and a ``frames.jsonl`` file and calls it; :func:`format_table`
renders a score for people. Everything here is pure except :func:`score_run` and the file readers it uses.

Definitions (``F`` is a frame's labelled faulty set, ``E`` the frame's excluded set):

- A frame at time ``t`` holds the ranges of the window ``[t - w, t]`` before it (``w`` = ``label_window_s``,
  by default the median frame period: a frame's ranges are up to one period old; the range table may keep
  older ones, so callers can widen it). Its label ``F`` is the labelled faulty set at the window's centre,
  ``t - w/2``. A frame whose window *straddles* a label change (a change more than
  :data:`WINDOW_EDGE_FRACTION` of ``w`` inside either end; a change at a frame's time belongs to the next
  frame; with ``label_lag_s`` = ``l`` a change recorded at ``T`` may be anywhere in ``(T - l, T]``, and
  :func:`score_run` sets ``l`` to one round of a simulated run, which labels each round by its start) holds
  ranges of two labels: it is *left out* of every statistic below except the link reports, and
  counted in ``left_out_frames``. With ``w = 0`` the label is that at ``t`` and no frame is left out. A node
  still excluded after its fault ended is then excluded on frames that hold none of its faulty ranges: a
  false exclusion (a false alarm on a nominal frame, class *other* on another node's fault frame).
- Everything else is computed on the frames kept, in time order. A frame is a *fault frame* when ``F`` is
  non-empty, else a *nominal frame*.
- The paper's classes of a fault frame: *right* when ``E`` is non-empty and ``E`` is a subset of ``F``;
  *other* when ``E`` holds a node outside ``F``; *none* when ``E`` is empty. *Exact* (a sub-class of right)
  when ``E == F``. Shares are reported of the fault frames, and of all frames as the paper normalises them.
- A *false alarm* is a nominal frame with a non-empty ``E``.
- A *fault interval* is a maximal run of consecutive frames (in time order) with the same non-empty ``F``.
  It is *detected* at the first of its frames with ``F`` a subset of ``E``; the (onset) latency is that
  frame's time minus the time of the interval's first frame, also given in frames (divided by the median
  frame period). The same is reported over the *observable onsets*: the intervals whose first frame has an
  observability of at least :data:`OBSERVABLE_SIGMA`.
- *Release latency*: an interval *ends* the fault of the nodes ``R`` of its ``F`` that are not in the ``F``
  of the next frame; intervals after which no frame follows, or with ``R`` empty, are not counted. Its
  release latency is the time from the first frame after it to the first frame from then on that excludes no
  node of ``R`` (0 when that first frame already excludes none), also in frames. An interval is *never
  released* when a node of ``R`` is labelled faulty again, or the run ends, before that frame.
- Position error: for every frame, the *honest placed* nodes (not in ``F``, with ground truth and a finite
  estimated position) are aligned to the truth by the best rigid transform with reflection; errors are the
  per-node distances after alignment, in x and y. Frames with fewer than :data:`MIN_NODES_FOR_ERROR` such
  nodes are skipped. The Cramer-Rao bound of each scored frame is that of the true layout of the same nodes
  with all links measured at noise ``sigma``; ``rmse_over_crb`` is the RMSE divided by the RMS of the
  per-frame bounds.
- ROC AUC from the per-node scores: positives are the (frame, node) pairs with the node in ``F``; negatives
  are either every (frame, node) pair with the node not in ``F`` (nominal frames and the honest nodes of
  fault frames: :attr:`RocStats.auc`), or the pairs of nominal frames only (:attr:`RocStats.auc_nominal`).
  Pairs without a finite score are left out. AUC is the Mann-Whitney statistic, ties counting one half.
- Observability of a fault frame: how many sigma of range residual the fault leaves after a fault-free
  least-squares fit (computed by the simulator, which knows the fault, at the start of each ranging round;
  values given by time are matched to the centres of the frames' windows). A *miss* is a fault frame that is
  not *right*; misses are *explained* by observability when the frame is below :data:`OBSERVABLE_SIGMA`.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import types
import typing
from bisect import bisect_left, bisect_right
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import MISSING, asdict, dataclass, fields, is_dataclass, replace
from enum import Enum, unique
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from agent.estimation import EstimationError, align_rigid, crb_position_rmse
from protocol import logs
from sim_harness.errors import HarnessError

__all__ = [
    "CLEARLY_OBSERVABLE_SIGMA",
    "DEFAULT_SIGMA_M",
    "MIN_NODES_FOR_ERROR",
    "OBSERVABILITY_FILE",
    "OBSERVABLE_SIGMA",
    "PAPER_REFERENCE",
    "WINDOW_EDGE_FRACTION",
    "AllFrameShares",
    "ErrorStats",
    "FaultClassShares",
    "FaultOutcome",
    "LatencyStats",
    "LinkStats",
    "NominalStats",
    "ObservabilityStats",
    "PositionStats",
    "ReleaseStats",
    "RocStats",
    "Score",
    "ScoreError",
    "ScoreInputError",
    "classify_fault_frame",
    "format_table",
    "read_observability",
    "roc_auc",
    "score_frames",
    "score_run",
]

DEFAULT_SIGMA_M = 0.07
"""Range noise in metres assumed when a run directory has no ``meta.json`` with a ``sigma``."""
OBSERVABLE_SIGMA = 5.0
"""A fault frame whose observability is at least this many sigma counts as observable."""
CLEARLY_OBSERVABLE_SIGMA = 10.0
"""A fault frame whose observability is at least this many sigma counts as clearly observable."""
MIN_NODES_FOR_ERROR = 3
"""Fewest honest placed nodes for which a frame's position error is scored."""
WINDOW_EDGE_FRACTION = 1e-3
"""A label change within this fraction of the label window from either end of a frame's window counts as
outside it (a change at a frame's time belongs to the next frame; frame times are written to 1 us)."""
OBSERVABILITY_FILE = "observability.csv"
"""Optional file of a run directory (this project's own, not an interchange format): columns
``t,observability_sigma``, the observability of the labelled fault at time ``t`` in sigma."""
PAPER_REFERENCE: Mapping[str, tuple[float, float, float]] = types.MappingProxyType(
    {"multilateration": (46.0, 0.0, 4.0), "gradient descent": (12.0, 8.0, 29.0)}
)
"""The paper's confusion matrix on anomalous data: (right, other, none) in % of all frames, per method."""


class ScoreError(HarnessError):
    """Base class of the errors raised while scoring."""


class ScoreInputError(ScoreError, ValueError):
    """Scoring input is missing or malformed (a file, a column, a value or an argument)."""


# -- protocols of the inputs ---------------------------------------------------------------------------------


class FrameLike(Protocol):
    """What scoring reads from an estimation frame (``protocol.logs.FrameRecord`` satisfies it)."""

    @property
    def t(self) -> float: ...
    @property
    def positions(self) -> Mapping[str, Sequence[float]]: ...
    @property
    def excluded(self) -> Collection[str]: ...
    @property
    def scores(self) -> Mapping[str, float]: ...


class TruthLike(Protocol):
    """Ground truth: node positions at a time (``protocol.logs.Truth`` satisfies it)."""

    def at(self, t: float) -> Mapping[str, np.ndarray]: ...


class LabelsLike(Protocol):
    """Fault labels: the faulty set at a time (``protocol.logs.Labels`` satisfies it).

    When the object also has ``times`` and ``faulty`` (its rows: start times and the faulty set from each),
    label changes inside a frame's window are found exactly; otherwise ``faulty_at`` is compared at both ends
    of the window and its centre, which misses a change that is undone inside one window."""

    def faulty_at(self, t: float) -> frozenset[str]: ...


ObservabilityInput = Mapping[float, float] | Sequence[float | None] | np.ndarray
"""Per-frame observability in sigma: a mapping from time to value (matched to the nearest frame time), or a
sequence aligned with the frames as given; NaN or None means unknown."""
BadLinks = Collection[tuple[str, str]] | Callable[[float], Collection[tuple[str, str]]]
"""The truly anomalous links: a fixed collection of node pairs, or a function of time giving one."""


# -- result types --------------------------------------------------------------------------------------------


@unique
class FaultOutcome(Enum):
    """The paper's class of a fault frame."""

    RIGHT = "right"
    """Something was excluded and every excluded node is labelled faulty."""
    OTHER = "other"
    """Some excluded node is not labelled faulty."""
    NONE = "none"
    """Nothing was excluded."""


@dataclass(frozen=True)
class FaultClassShares:
    """The paper's classes over the fault frames."""

    frames: int
    """Number of fault frames."""
    right: int
    """Fault frames classed right."""
    other: int
    """Fault frames classed other."""
    none: int
    """Fault frames classed none."""
    exact: int
    """Fault frames whose excluded set equals the faulty set (a subset of right)."""
    right_pct: float | None
    """Right, in % of the fault frames (None without fault frames)."""
    other_pct: float | None
    """Other, in % of the fault frames."""
    none_pct: float | None
    """None, in % of the fault frames."""
    exact_pct: float | None
    """Exact, in % of the fault frames."""


@dataclass(frozen=True)
class AllFrameShares:
    """The paper's normalisation: every cell in % of all frames (the five values sum to 100)."""

    right_pct: float | None
    """Fault frames classed right, in % of all frames."""
    other_pct: float | None
    """Fault frames classed other, in % of all frames."""
    none_pct: float | None
    """Fault frames classed none, in % of all frames."""
    nominal_clean_pct: float | None
    """Nominal frames with nothing excluded, in % of all frames."""
    nominal_alarm_pct: float | None
    """Nominal frames with an exclusion (false alarms), in % of all frames."""


@dataclass(frozen=True)
class NominalStats:
    """Exclusions on nominal frames."""

    frames: int
    """Number of nominal frames."""
    false_alarms: int
    """Nominal frames with a non-empty excluded set."""
    false_alarm_pct: float | None
    """False alarms in % of the nominal frames (None without nominal frames)."""
    exclusions_per_node: dict[str, int]
    """How many nominal frames excluded each node (only nodes excluded at least once)."""


@dataclass(frozen=True)
class LatencyStats:
    """Time from the start of each fault interval to its detection."""

    intervals: int
    """Number of fault intervals."""
    detected: int
    """Intervals with a frame that excluded every faulty node."""
    frame_period_s: float | None
    """Median time between consecutive frames in seconds (None with fewer than two frame times)."""
    median_s: float | None
    """Median latency of the detected intervals in seconds."""
    p90_s: float | None
    """90th percentile of the latency of the detected intervals in seconds."""
    median_frames: float | None
    """Median latency in frame periods."""
    p90_frames: float | None
    """90th percentile of the latency in frame periods."""
    latencies_s: tuple[float, ...]
    """Latency of every detected interval in seconds, in time order."""
    observable: LatencyStats | None = None
    """The same over the observable onsets only (intervals whose first frame has an observability of at
    least OBSERVABLE_SIGMA); None when no observability values were given (and in its own value)."""


@dataclass(frozen=True)
class ReleaseStats:
    """Time from the end of each fault to the re-admission of the nodes whose fault ended."""

    intervals: int
    """Fault intervals that end some node's fault before the run ends (followed by a frame scored without
    that node in its labelled faulty set)."""
    released: int
    """Of those, intervals whose ended nodes were all no longer excluded at some frame before the next fault
    of one of them and before the end of the run."""
    never_released: int
    """``intervals - released``."""
    frame_period_s: float | None
    """Median time between consecutive frames in seconds (None with fewer than two frame times)."""
    median_s: float | None
    """Median release latency of the released intervals in seconds."""
    p90_s: float | None
    """90th percentile of the release latency of the released intervals in seconds."""
    median_frames: float | None
    """Median release latency in frame periods."""
    p90_frames: float | None
    """90th percentile of the release latency in frame periods."""
    latencies_s: tuple[float, ...]
    """Release latency of every released interval in seconds, in time order."""


@dataclass(frozen=True)
class ErrorStats:
    """Position errors of honest nodes after rigid alignment to truth."""

    samples: int
    """Number of (frame, node) errors."""
    frames: int
    """Number of frames contributing."""
    median_m: float | None
    """Median error in metres (None without samples)."""
    rmse_m: float | None
    """Root-mean-square error in metres."""
    p95_m: float | None
    """95th percentile of the error in metres."""
    crb_rms_m: float | None
    """RMS over the frames of the Cramer-Rao bound on the per-node RMSE in metres (None when not computed)."""
    rmse_over_crb: float | None
    """``rmse_m / crb_rms_m``: how far above the bound the estimate is (1 is optimal)."""


@dataclass(frozen=True)
class PositionStats:
    """Position accuracy of the honest nodes."""

    nominal: ErrorStats
    """Errors on nominal frames."""
    fault: ErrorStats
    """Errors of the honest nodes on fault frames."""
    overall: ErrorStats
    """Errors on all frames."""
    per_node: dict[str, ErrorStats]
    """Errors per node over all frames where it is honest and placed (no bound per node)."""
    honest_placed_pct: float | None
    """Share of (frame, honest node with truth) pairs for which the frame has a finite position, in %."""
    frames_skipped: int
    """Frames not scored for position error: fewer than MIN_NODES_FOR_ERROR honest placed nodes."""


@dataclass(frozen=True)
class RocStats:
    """Separation of faulty from honest nodes by the per-node anomaly scores."""

    positives: int
    """(frame, node) pairs with the node labelled faulty and a finite score."""
    negatives: int
    """(frame, node) pairs with the node not labelled faulty and a finite score, on any frame."""
    negatives_nominal: int
    """Negative pairs on nominal frames."""
    auc: float | None
    """ROC AUC with all negatives (nominal frames and honest nodes of fault frames); None if a class is
    empty."""
    auc_nominal: float | None
    """ROC AUC with the negatives of nominal frames only; None if a class is empty."""


@dataclass(frozen=True)
class ObservabilityStats:
    """Detection on fault frames split by how observable the fault was."""

    frames: int
    """Fault frames with a known observability value."""
    right_pct: float | None
    """Right, in % of those frames."""
    observable_frames: int
    """Of those, frames at or above OBSERVABLE_SIGMA."""
    right_pct_observable: float | None
    """Right, in % of the observable frames."""
    clear_frames: int
    """Of those, frames at or above CLEARLY_OBSERVABLE_SIGMA."""
    right_pct_clear: float | None
    """Right, in % of the clearly observable frames."""
    misses: int
    """Fault frames with a known value that are not right (classed other or none)."""
    misses_unobservable: int
    """Misses on frames below OBSERVABLE_SIGMA."""
    misses_explained_pct: float | None
    """``misses_unobservable / misses`` in % (None without misses)."""
    median_sigma: float | None
    """Median observability of the fault frames with a value, in sigma."""
    unknown_frames: int
    """Fault frames without an observability value."""


@dataclass(frozen=True)
class LinkStats:
    """Reports of anomalous links against the true bad links."""

    bad_link_frames: int
    """(frame, true bad link) pairs."""
    detected: int
    """Of those, pairs where the frame reported the link."""
    detection_pct: float | None
    """``detected / bad_link_frames`` in % (None without bad links)."""
    false_reports: int
    """(frame, reported link) pairs where the link is not truly bad."""
    false_reports_per_frame: float | None
    """Mean number of false link reports per frame."""


@dataclass(frozen=True)
class Score:
    """Everything measured on one run. ``to_dict`` gives plain JSON data; ``from_dict`` reads it back."""

    frames: int
    """Number of frames scored (``fault_frames + nominal_frames``; frames left out are not counted)."""
    fault_frames: int
    """Frames with a non-empty labelled faulty set."""
    nominal_frames: int
    """Frames with an empty labelled faulty set."""
    sigma_m: float
    """Range noise in metres used for the Cramer-Rao bound."""
    duration_s: float | None
    """Time from the first to the last frame in seconds."""
    fault: FaultClassShares
    """The paper's classes over the fault frames."""
    of_all_frames: AllFrameShares
    """The paper's classes in % of all frames, as the paper reports them."""
    nominal: NominalStats
    """False alarms on nominal frames."""
    latency: LatencyStats
    """Detection latency per fault interval."""
    position: PositionStats
    """Position error of the honest nodes."""
    roc: RocStats
    """ROC AUC of the per-node scores."""
    observability: ObservabilityStats | None
    """Detection split by fault observability; None when no observability values were given."""
    links: LinkStats | None
    """Link-report accuracy; None when no true bad links were given."""
    notes: tuple[str, ...] = ()
    """Remarks on the input (missing optional files, skipped rows)."""
    left_out_frames: int = 0
    """Frames whose label window straddles a label change, left out of every statistic that depends on the
    label (all but ``duration_s`` and ``links``); not counted in ``frames``."""
    label_window_s: float | None = None
    """Length in seconds of the window before each frame's time whose centre gives the frame's label (0:
    the label at the frame's time); None in scores written before the window existed."""
    release: ReleaseStats | None = None
    """Release latency per ended fault interval; None in scores written before it was measured."""
    label_lag_s: float | None = None
    """How late a label change was taken to be recorded, in seconds (see ``score_frames``); None in scores
    written before it existed."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable data (nested dicts, lists, numbers, strings, None)."""
        return _to_json(asdict(self))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Score:
        """Inverse of :meth:`to_dict`. Raises :class:`ScoreInputError` on data of the wrong shape."""
        return _from_json(cls, data, "Score")


# -- pure scoring --------------------------------------------------------------------------------------------


def classify_fault_frame(excluded: Collection[str], faulty: Collection[str]) -> FaultOutcome:
    """The paper's class of a fault frame, given its excluded set and its labelled faulty set."""
    e = set(excluded)
    if not e:
        return FaultOutcome.NONE
    return FaultOutcome.RIGHT if e <= set(faulty) else FaultOutcome.OTHER


def roc_auc(
    positive_scores: Sequence[float] | np.ndarray, negative_scores: Sequence[float] | np.ndarray
) -> float | None:
    """Area under the ROC curve: the probability that a positive scores above a negative, ties counting half.

    Computed from ranks (Mann-Whitney U / (n_pos * n_neg)). NaN scores are dropped (infinities are kept and
    rank at the ends). Returns None when either class is empty.
    """
    pos = np.asarray(positive_scores, dtype=float).reshape(-1)
    neg = np.asarray(negative_scores, dtype=float).reshape(-1)
    pos = pos[~np.isnan(pos)]
    neg = neg[~np.isnan(neg)]
    if pos.size == 0 or neg.size == 0:
        return None
    ranks = _average_ranks(np.concatenate([pos, neg]))
    u = ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def score_frames(
    frames: Sequence[FrameLike],
    truth: TruthLike,
    labels: LabelsLike,
    sigma: float = DEFAULT_SIGMA_M,
    observability: ObservabilityInput | None = None,
    bad_links: BadLinks | None = None,
    *,
    label_window_s: float | None = None,
    label_lag_s: float = 0.0,
) -> Score:
    """Score estimation frames against ground truth and labels.

    Args:
        frames: the estimation frames (any order; scored in time order).
        truth: ground truth; ``truth.at(t)`` gives ``{node: (2,) or (3,) position}`` at time t.
        labels: fault labels; ``labels.faulty_at(t)`` gives the faulty set at time t.
        sigma: range noise standard deviation in metres, for the Cramer-Rao bound.
        observability: per-frame observability in sigma (see :data:`ObservabilityInput`), or None.
        bad_links: the truly anomalous links (see :data:`BadLinks`), or None to skip link scoring.
        label_window_s: the window ``[t - w, t]`` of ranges a frame at ``t`` holds: the frame's label is taken
            at ``t - w/2`` and a frame whose window straddles a label change is left out. None: the median
            frame period (0 with fewer than two frame times); 0: the label at ``t``, nothing left out.
        label_lag_s: how late a label change may be recorded: a change at ``T`` happened in
            ``(T - label_lag_s, T]``, and a frame whose window overlaps that span is left out (a simulated
            run labels each round by its start, so its changes are up to one round late).

    Raises:
        ScoreInputError: non-positive sigma, a negative or non-finite label window or lag, a non-finite frame
            time, or an observability sequence whose length differs from the number of frames.
    """
    if isinstance(sigma, bool) or not (isinstance(sigma, int | float) and math.isfinite(sigma) and sigma > 0):
        raise ScoreInputError(f"sigma must be a positive number of metres, got {sigma!r}")
    for name, value in (("label_window_s", label_window_s), ("label_lag_s", label_lag_s)):
        if value is not None and not _non_negative(value):
            raise ScoreInputError(f"{name} must be a non-negative number of seconds, got {value!r}")
    frames = list(frames)
    for k, frame in enumerate(frames):
        if not math.isfinite(float(frame.t)):
            raise ScoreInputError(f"frame {k} has a non-finite time {frame.t!r}")
    period = _median_period(np.array([float(f.t) for f in frames]))
    window = float(label_window_s) if label_window_s is not None else (period or 0.0)
    obs_values = _observability_per_frame(frames, observability, window)
    order = sorted(range(len(frames)), key=lambda k: float(frames[k].t))
    all_times = np.array([float(frames[k].t) for k in order])
    faulty_all, straddles = _frame_labels(all_times, labels, window, float(label_lag_s))
    kept = [j for j, left_out in enumerate(straddles) if not left_out]
    ordered = [frames[k] for k in order]
    frames = [ordered[j] for j in kept]
    if obs_values is not None:
        obs_values = [obs_values[order[j]] for j in kept]

    times = all_times[kept]
    faulty = [faulty_all[j] for j in kept]
    excluded = [frozenset(f.excluded) for f in frames]
    notes: list[str] = []

    fault_idx = [k for k, fs in enumerate(faulty) if fs]
    nominal_idx = [k for k, fs in enumerate(faulty) if not fs]
    outcomes = {k: classify_fault_frame(excluded[k], faulty[k]) for k in fault_idx}

    fault_shares = _fault_shares(outcomes, excluded, faulty)
    nominal = _nominal_stats(nominal_idx, excluded)
    of_all = _all_frame_shares(len(frames), fault_shares, nominal)
    intervals = _fault_intervals(faulty)
    latency = _latency(times, faulty, excluded, period, intervals)
    if obs_values is not None:
        observable = [(s, e) for s, e in intervals if (obs_values[s] or 0.0) >= OBSERVABLE_SIGMA]
        latency = replace(latency, observable=_latency(times, faulty, excluded, period, observable))
    release = _release(times, faulty, excluded, period, intervals)
    position = _position_stats(frames, truth, faulty, sigma)
    roc = _roc_stats(frames, faulty)
    obs_stats = None if obs_values is None else _observability_stats(fault_idx, outcomes, obs_values)
    link_stats = None if bad_links is None else _link_stats(ordered, bad_links)
    if position.frames_skipped:
        notes.append(
            f"{position.frames_skipped} frame(s) had fewer than {MIN_NODES_FOR_ERROR} honest placed nodes "
            "and were not scored for position error"
        )

    return Score(
        frames=len(frames),
        fault_frames=len(fault_idx),
        nominal_frames=len(nominal_idx),
        sigma_m=float(sigma),
        duration_s=float(all_times[-1] - all_times[0]) if len(all_times) else None,
        fault=fault_shares,
        of_all_frames=of_all,
        nominal=nominal,
        latency=latency,
        position=position,
        roc=roc,
        observability=obs_stats,
        links=link_stats,
        notes=tuple(notes),
        left_out_frames=len(all_times) - len(kept),
        label_window_s=window,
        release=release,
        label_lag_s=float(label_lag_s),
    )


def _non_negative(value: Any) -> bool:
    return (
        not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value) and value >= 0
    )


def _pct(part: int, whole: int) -> float | None:
    return 100.0 * part / whole if whole else None


def _fault_shares(
    outcomes: Mapping[int, FaultOutcome], excluded: Sequence[frozenset[str]], faulty: Sequence[frozenset[str]]
) -> FaultClassShares:
    counts = Counter(outcomes.values())
    n = len(outcomes)
    exact = sum(1 for k in outcomes if excluded[k] == faulty[k])
    return FaultClassShares(
        frames=n,
        right=counts[FaultOutcome.RIGHT],
        other=counts[FaultOutcome.OTHER],
        none=counts[FaultOutcome.NONE],
        exact=exact,
        right_pct=_pct(counts[FaultOutcome.RIGHT], n),
        other_pct=_pct(counts[FaultOutcome.OTHER], n),
        none_pct=_pct(counts[FaultOutcome.NONE], n),
        exact_pct=_pct(exact, n),
    )


def _nominal_stats(nominal_idx: Sequence[int], excluded: Sequence[frozenset[str]]) -> NominalStats:
    alarms = [k for k in nominal_idx if excluded[k]]
    per_node = Counter(node for k in alarms for node in excluded[k])
    return NominalStats(
        frames=len(nominal_idx),
        false_alarms=len(alarms),
        false_alarm_pct=_pct(len(alarms), len(nominal_idx)),
        exclusions_per_node=dict(sorted(per_node.items(), key=lambda kv: _node_key(kv[0]))),
    )


def _all_frame_shares(total: int, fault: FaultClassShares, nominal: NominalStats) -> AllFrameShares:
    return AllFrameShares(
        right_pct=_pct(fault.right, total),
        other_pct=_pct(fault.other, total),
        none_pct=_pct(fault.none, total),
        nominal_clean_pct=_pct(nominal.frames - nominal.false_alarms, total),
        nominal_alarm_pct=_pct(nominal.false_alarms, total),
    )


def _fault_intervals(faulty: Sequence[frozenset[str]]) -> list[tuple[int, int]]:
    """``(start, stop)`` index ranges of the maximal runs of consecutive frames with one non-empty set."""
    out: list[tuple[int, int]] = []
    k = 0
    n = len(faulty)
    while k < n:
        if not faulty[k]:
            k += 1
            continue
        start = k
        while k < n and faulty[k] == faulty[start]:
            k += 1
        out.append((start, k))
    return out


def _summary(values: Sequence[float], period: float | None) -> tuple[float | None, ...]:
    """``(median_s, p90_s, median_frames, p90_frames)`` of latencies in seconds."""
    if not values:
        return None, None, None, None
    median = float(np.median(values))
    p90 = float(np.percentile(values, 90))
    if not period:
        return median, p90, None, None
    return median, p90, median / period, p90 / period


def _latency(
    times: np.ndarray,
    faulty: Sequence[frozenset[str]],
    excluded: Sequence[frozenset[str]],
    period: float | None,
    intervals: Sequence[tuple[int, int]],
) -> LatencyStats:
    latencies: list[float] = []
    for start, stop in intervals:
        hit = next((j for j in range(start, stop) if faulty[start] <= excluded[j]), None)
        if hit is not None:
            latencies.append(float(times[hit] - times[start]))
    median, p90, median_frames, p90_frames = _summary(latencies, period)
    return LatencyStats(
        intervals=len(intervals),
        detected=len(latencies),
        frame_period_s=period,
        median_s=median,
        p90_s=p90,
        median_frames=median_frames,
        p90_frames=p90_frames,
        latencies_s=tuple(latencies),
    )


def _release(
    times: np.ndarray,
    faulty: Sequence[frozenset[str]],
    excluded: Sequence[frozenset[str]],
    period: float | None,
    intervals: Sequence[tuple[int, int]],
) -> ReleaseStats:
    latencies: list[float] = []
    ended = 0
    for _, stop in intervals:
        if stop >= len(faulty):
            continue  # the run ends during the fault
        nodes = faulty[stop - 1] - faulty[stop]
        if not nodes:
            continue  # every node of the interval stays faulty (another node joined)
        ended += 1
        for j in range(stop, len(faulty)):
            if faulty[j] & nodes:
                break  # the next fault of one of the nodes came first
            if not excluded[j] & nodes:
                latencies.append(float(times[j] - times[stop]))
                break
    median, p90, median_frames, p90_frames = _summary(latencies, period)
    return ReleaseStats(
        intervals=ended,
        released=len(latencies),
        never_released=ended - len(latencies),
        frame_period_s=period,
        median_s=median,
        p90_s=p90,
        median_frames=median_frames,
        p90_frames=p90_frames,
        latencies_s=tuple(latencies),
    )


def _frame_labels(
    times: np.ndarray, labels: LabelsLike, window: float, lag: float
) -> tuple[list[frozenset[str]], list[bool]]:
    """Per frame time: the label at the centre of its window ``[t - window, t]``, and whether a label change
    may lie inside the window (more than ``WINDOW_EDGE_FRACTION * window`` from both ends; a change recorded
    at ``T`` lies in ``(T - lag, T]``). Nothing straddles a window of 0."""
    centre = [frozenset(labels.faulty_at(float(t) - 0.5 * window)) for t in times]
    if window <= 0:
        return centre, [False] * len(centre)
    edge = WINDOW_EDGE_FRACTION * window
    lows = [float(t) - window + edge for t in times]
    highs = [float(t) - edge + lag for t in times]  # a change recorded before t - edge + lag may be inside
    changes = _label_changes(labels)
    if changes is not None:
        straddles = [
            bisect_right(changes, lo) < bisect_left(changes, hi) for lo, hi in zip(lows, highs, strict=True)
        ]
    else:
        straddles = [
            frozenset(labels.faulty_at(lo)) != c or frozenset(labels.faulty_at(hi)) != c
            for lo, hi, c in zip(lows, highs, centre, strict=True)
        ]
    return centre, straddles


def _label_changes(labels: LabelsLike) -> list[float] | None:
    """The times at which the faulty set changes, when the labels expose their rows (``times`` and
    ``faulty``, as :class:`protocol.logs.Labels` does); None otherwise."""
    row_times = getattr(labels, "times", None)
    row_sets = getattr(labels, "faulty", None)
    if row_times is None or row_sets is None or callable(row_times) or callable(row_sets):
        return None
    try:
        rows = sorted(zip((float(t) for t in row_times), (frozenset(f) for f in row_sets), strict=True))
    except (TypeError, ValueError):
        return None
    out: list[float] = []
    previous: frozenset[str] = frozenset()
    for t, nodes in rows:
        if nodes != previous:
            out.append(t)
        previous = nodes
    return out


def _position_stats(
    frames: Sequence[FrameLike], truth: TruthLike, faulty: Sequence[frozenset[str]], sigma: float
) -> PositionStats:
    errors: dict[bool, list[np.ndarray]] = {False: [], True: []}
    crbs: dict[bool, list[float]] = {False: [], True: []}
    per_node: dict[str, list[float]] = {}
    honest_with_truth = 0
    honest_placed = 0
    skipped = 0
    for frame, fset in zip(frames, faulty, strict=True):
        t = float(frame.t)
        true_pos = {n: planar(p) for n, p in truth.at(t).items()}
        honest = sorted((n for n, p in true_pos.items() if n not in fset and p is not None), key=_node_key)
        estimated = {n: planar(frame.positions.get(n)) for n in honest}
        placed = [n for n in honest if estimated[n] is not None]
        honest_with_truth += len(honest)
        honest_placed += len(placed)
        if len(placed) < MIN_NODES_FOR_ERROR:
            skipped += 1
            continue
        est = np.array([estimated[n] for n in placed])
        tru = np.array([true_pos[n] for n in placed])
        rot, trans = align_rigid(est, tru, reflection=True)
        err = np.linalg.norm(est @ rot.T + trans - tru, axis=1)
        is_fault = bool(fset)
        errors[is_fault].append(err)
        for n, e in zip(placed, err, strict=True):
            per_node.setdefault(n, []).append(float(e))
        with contextlib.suppress(EstimationError):  # a degenerate true layout has no bound
            crbs[is_fault].append(crb_position_rmse(tru, sigma))
    nominal = _error_stats(errors[False], crbs[False])
    fault = _error_stats(errors[True], crbs[True])
    overall = _error_stats(errors[False] + errors[True], crbs[False] + crbs[True])
    nodes = {
        n: _error_stats([np.array(v)], [], frames=len(v))
        for n, v in sorted(per_node.items(), key=lambda kv: _node_key(kv[0]))
    }
    return PositionStats(
        nominal=nominal,
        fault=fault,
        overall=overall,
        per_node=nodes,
        honest_placed_pct=_pct(honest_placed, honest_with_truth),
        frames_skipped=skipped,
    )


def _error_stats(
    errors: Sequence[np.ndarray], crbs: Sequence[float], frames: int | None = None
) -> ErrorStats:
    flat = np.concatenate(errors) if errors else np.zeros(0)
    if flat.size == 0:
        return ErrorStats(0, 0, None, None, None, None, None)
    rmse = float(np.sqrt(np.mean(flat**2)))
    crb_rms = float(np.sqrt(np.mean(np.square(crbs)))) if len(crbs) else None
    return ErrorStats(
        samples=int(flat.size),
        frames=len(errors) if frames is None else frames,
        median_m=float(np.median(flat)),
        rmse_m=rmse,
        p95_m=float(np.percentile(flat, 95)),
        crb_rms_m=crb_rms,
        rmse_over_crb=rmse / crb_rms if crb_rms else None,
    )


def _roc_stats(frames: Sequence[FrameLike], faulty: Sequence[frozenset[str]]) -> RocStats:
    pos: list[float] = []
    neg: list[float] = []
    neg_nominal: list[float] = []
    for frame, fset in zip(frames, faulty, strict=True):
        for node, value in frame.scores.items():
            s = _finite_or_none(value)
            if s is None:
                continue
            if node in fset:
                pos.append(s)
            else:
                neg.append(s)
                if not fset:
                    neg_nominal.append(s)
    return RocStats(
        positives=len(pos),
        negatives=len(neg),
        negatives_nominal=len(neg_nominal),
        auc=roc_auc(pos, neg),
        auc_nominal=roc_auc(pos, neg_nominal),
    )


def _observability_stats(
    fault_idx: Sequence[int], outcomes: Mapping[int, FaultOutcome], values: Sequence[float | None]
) -> ObservabilityStats:
    known = [k for k in fault_idx if values[k] is not None]
    observable = [k for k in known if values[k] >= OBSERVABLE_SIGMA]  # type: ignore[operator]
    clear = [k for k in known if values[k] >= CLEARLY_OBSERVABLE_SIGMA]  # type: ignore[operator]

    def right(ks: Sequence[int]) -> int:
        return sum(1 for k in ks if outcomes[k] is FaultOutcome.RIGHT)

    misses = [k for k in known if outcomes[k] is not FaultOutcome.RIGHT]
    unobservable = [k for k in misses if values[k] < OBSERVABLE_SIGMA]  # type: ignore[operator]
    return ObservabilityStats(
        frames=len(known),
        right_pct=_pct(right(known), len(known)),
        observable_frames=len(observable),
        right_pct_observable=_pct(right(observable), len(observable)),
        clear_frames=len(clear),
        right_pct_clear=_pct(right(clear), len(clear)),
        misses=len(misses),
        misses_unobservable=len(unobservable),
        misses_explained_pct=_pct(len(unobservable), len(misses)),
        median_sigma=float(np.median([values[k] for k in known])) if known else None,
        unknown_frames=len(fault_idx) - len(known),
    )


def _link_stats(frames: Sequence[FrameLike], bad_links: BadLinks) -> LinkStats:
    fixed = None if callable(bad_links) else _link_set(bad_links, "bad_links")
    total = detected = false_reports = 0
    for frame in frames:
        truth_links = fixed if fixed is not None else _link_set(bad_links(float(frame.t)), "bad_links(t)")  # type: ignore[operator]
        reported = _link_set(getattr(frame, "links", None) or (), f"frame t={frame.t} links")
        total += len(truth_links)
        detected += len(truth_links & reported)
        false_reports += len(reported - truth_links)
    return LinkStats(
        bad_link_frames=total,
        detected=detected,
        detection_pct=_pct(detected, total),
        false_reports=false_reports,
        false_reports_per_frame=false_reports / len(frames) if frames else None,
    )


def _link_set(links: Iterable[Sequence[str]], where: str) -> frozenset[tuple[str, str]]:
    out = set()
    for link in links:
        pair = tuple(str(x) for x in link)
        if len(pair) != 2:
            raise ScoreInputError(f"{where}: a link must be a pair of node ids, got {link!r}")
        a, b = pair
        out.add((a, b) if a <= b else (b, a))
    return frozenset(out)


def _observability_per_frame(
    frames: Sequence[FrameLike], observability: ObservabilityInput | None, window: float
) -> list[float | None] | None:
    """Observability value per frame (in the given frame order), None where unknown; a mapping by time is
    matched to the centres of the frames' label windows."""
    if observability is None:
        return None
    if isinstance(observability, Mapping):
        return _match_by_time([float(f.t) - 0.5 * window for f in frames], observability)
    values = list(observability)
    if len(values) != len(frames):
        raise ScoreInputError(
            f"observability has {len(values)} values but there are {len(frames)} frames; "
            "pass a sequence aligned with the frames or a mapping from time to value"
        )
    return [_finite_or_none(v) for v in values]


def _match_by_time(frame_times: Sequence[float], mapping: Mapping[float, float]) -> list[float | None]:
    """For each frame time, the value of the nearest mapping time, if within half the larger of the median
    frame period and the median spacing of the mapping's times (exact match only when neither is known).
    Of two mapping times equally near (to a millionth of that tolerance) the earlier one is taken: a value
    sampled at the start of a round holds over the round."""
    items = sorted((float(t), _finite_or_none(v)) for t, v in mapping.items() if math.isfinite(float(t)))
    if not items:
        return [None] * len(frame_times)
    keys = np.array([t for t, _ in items])
    spacing = [p for p in (_median_period(np.array(sorted(frame_times))), _median_period(keys)) if p]
    tol = 0.5 * max(spacing) if spacing else 1e-9
    ts = np.asarray(frame_times, dtype=float)
    right = np.clip(np.searchsorted(keys, ts), 0, len(keys) - 1)
    left = np.clip(right - 1, 0, len(keys) - 1)
    nearest = np.where(np.abs(keys[left] - ts) <= np.abs(keys[right] - ts) + 1e-6 * tol, left, right)
    return [
        items[j][1] if abs(keys[j] - t) <= tol + 1e-12 else None for j, t in zip(nearest, ts, strict=True)
    ]


def _median_period(times: np.ndarray) -> float | None:
    diffs = np.diff(np.unique(times))
    return float(np.median(diffs)) if diffs.size else None


def _average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks with ties given their average rank."""
    order = np.argsort(values, kind="mergesort")
    sorted_vals = values[order]
    ranks = np.empty(values.size)
    starts = np.flatnonzero(np.r_[True, sorted_vals[1:] != sorted_vals[:-1]])
    ends = np.r_[starts[1:], values.size]
    for s, e in zip(starts, ends, strict=True):
        ranks[order[s:e]] = 0.5 * (s + 1 + e)
    return ranks


def planar(value: Any) -> np.ndarray | None:
    """The first two coordinates of a position as a (2,) array, or None if missing or not finite."""
    if value is None:
        return None
    try:
        x, y = float(value[0]), float(value[1])
    except (TypeError, ValueError, IndexError, KeyError):
        return None
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    return np.array([x, y])


def _finite_or_none(value: Any) -> float | None:
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(v) else v


def _node_key(node: str) -> tuple[tuple[int, int, str], ...]:
    """Sort key of node ids: natural order ("2" before "10")."""
    return logs.natural_key(node)


# -- JSON ----------------------------------------------------------------------------------------------------


def _to_json(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_json(v) for v in value]
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def _from_json(tp: Any, data: Any, where: str) -> Any:
    """Build a value of type ``tp`` from JSON data; ``tp`` is a dataclass, ``X | None``, ``dict[str, X]``,
    ``tuple[X, ...]``, float, int or str."""
    if is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(data, Mapping):
            raise ScoreInputError(f"{where}: expected an object, got {type(data).__name__}")
        hints = typing.get_type_hints(tp)
        kwargs = {}
        for f in fields(tp):
            if f.name not in data:
                if f.default is not MISSING or f.default_factory is not MISSING:
                    continue
                raise ScoreInputError(f"{where}: missing key {f.name!r}")
            kwargs[f.name] = _from_json(hints[f.name], data[f.name], f"{where}.{f.name}")
        return tp(**kwargs)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if data is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _from_json(inner[0], data, where)
    if origin is dict:
        if not isinstance(data, Mapping):
            raise ScoreInputError(f"{where}: expected an object, got {type(data).__name__}")
        return {str(k): _from_json(args[1], v, f"{where}[{k!r}]") for k, v in data.items()}
    if origin is tuple:
        if not isinstance(data, list | tuple):
            raise ScoreInputError(f"{where}: expected a list, got {type(data).__name__}")
        return tuple(_from_json(args[0], v, f"{where}[{i}]") for i, v in enumerate(data))
    if tp is float:
        if isinstance(data, bool) or not isinstance(data, int | float):
            raise ScoreInputError(f"{where}: expected a number, got {data!r}")
        return float(data)
    if tp is int:
        if isinstance(data, bool) or not isinstance(data, int):
            raise ScoreInputError(f"{where}: expected an integer, got {data!r}")
        return data
    if tp is str:
        if not isinstance(data, str):
            raise ScoreInputError(f"{where}: expected a string, got {data!r}")
        return data
    raise ScoreInputError(f"{where}: cannot read a value of type {tp!r}")


# -- table ---------------------------------------------------------------------------------------------------


def _f(value: float | None, digits: int = 1, unit: str = "") -> str:
    return "-" if value is None else f"{value:.{digits}f}{unit}"


def _latency_text(stats: LatencyStats | ReleaseStats) -> str:
    return (
        f"median {_f(stats.median_s, 2, ' s')} ({_f(stats.median_frames, 1)} frames), "
        f"p90 {_f(stats.p90_s, 2, ' s')} ({_f(stats.p90_frames, 1)} frames)"
    )


def format_table(score: Score) -> str:
    """A plain-text report of a score, one section per measure."""
    s = score
    lines: list[str] = []
    lines.append(
        f"frames {s.frames} (fault {s.fault_frames}, nominal {s.nominal_frames}); "
        f"duration {_f(s.duration_s, 1, ' s')}; frame period {_f(s.latency.frame_period_s, 3, ' s')}; "
        f"sigma {s.sigma_m:.3f} m"
    )
    lines.append(
        f"Labels at the centre of each frame's window of {_f(s.label_window_s, 3, ' s')} "
        f"(changes up to {_f(s.label_lag_s, 3, ' s')} late); "
        f"left out {s.left_out_frames} frame(s) whose window straddles a label change"
    )
    lines.append("")
    fc = s.fault
    oa = s.of_all_frames
    lines.append(f"{'Fault frames':<34}{'right':>7}{'other':>8}{'none':>8}{'exact':>8}")
    lines.append(
        f"{f'  % of fault frames (n={fc.frames})':<34}{_f(fc.right_pct):>7}{_f(fc.other_pct):>8}"
        f"{_f(fc.none_pct):>8}{_f(fc.exact_pct):>8}"
    )
    lines.append(
        f"{'  % of all frames (paper norm.)':<34}{_f(oa.right_pct):>7}{_f(oa.other_pct):>8}"
        f"{_f(oa.none_pct):>8}   nominal clean {_f(oa.nominal_clean_pct)}, "
        f"nominal alarm {_f(oa.nominal_alarm_pct)}"
    )
    for method, (r, o, n) in PAPER_REFERENCE.items():
        lines.append(f"{f'  paper, {method}':<34}{r:>7.1f}{o:>8.1f}{n:>8.1f}")
    lines.append("")
    nm = s.nominal
    per_node = ", ".join(f"{k}:{v}" for k, v in nm.exclusions_per_node.items()) or "none"
    lines.append(
        f"Nominal frames: false alarms {nm.false_alarms}/{nm.frames} ({_f(nm.false_alarm_pct)} %); "
        f"exclusions per node: {per_node}"
    )
    lt = s.latency
    lines.append(
        f"Detection latency: {lt.detected}/{lt.intervals} fault intervals detected; {_latency_text(lt)}"
    )
    if lt.observable is not None:
        ol = lt.observable
        lines.append(
            f"  observable onsets (>= {OBSERVABLE_SIGMA:g} sigma): {ol.detected}/{ol.intervals} detected; "
            f"{_latency_text(ol)}"
        )
    if s.release is not None:
        rl = s.release
        lines.append(
            f"Release latency: {rl.released}/{rl.intervals} ended fault intervals released, "
            f"{rl.never_released} never; {_latency_text(rl)}"
        )
    lines.append("")
    ps = s.position
    lines.append(
        f"Position error of honest nodes after rigid alignment (placed {_f(ps.honest_placed_pct)} %, "
        f"frames skipped {ps.frames_skipped})"
    )
    lines.append("                   samples   median     RMSE      p95   CRB(RMS)  RMSE/CRB")
    rows: list[tuple[str, ErrorStats]] = [("nominal", ps.nominal), ("fault", ps.fault), ("all", ps.overall)]
    rows += [(f"node {k}", v) for k, v in ps.per_node.items()]
    for name, es in rows:
        lines.append(
            f"  {name:<15}{es.samples:>9}  {_f(es.median_m, 3):>7}  {_f(es.rmse_m, 3):>7}  "
            f"{_f(es.p95_m, 3):>7}  {_f(es.crb_rms_m, 3):>9}  {_f(es.rmse_over_crb, 2):>8}"
        )
    lines.append("")
    rc = s.roc
    lines.append(
        f"ROC AUC of node scores: {_f(rc.auc, 3)} (negatives: honest nodes of all frames, n={rc.negatives}); "
        f"{_f(rc.auc_nominal, 3)} (negatives: nominal frames only, n={rc.negatives_nominal}); "
        f"positives n={rc.positives}"
    )
    if s.observability is not None:
        ob = s.observability
        lines.append(
            f"Observability: right {_f(ob.right_pct)} % of {ob.frames} fault frames; "
            f"{_f(ob.right_pct_observable)} % of {ob.observable_frames} at >= {OBSERVABLE_SIGMA:g} sigma; "
            f"{_f(ob.right_pct_clear)} % of {ob.clear_frames} at >= {CLEARLY_OBSERVABLE_SIGMA:g} sigma; "
            f"misses explained (< {OBSERVABLE_SIGMA:g} sigma) {ob.misses_unobservable}/{ob.misses} "
            f"({_f(ob.misses_explained_pct)} %); median {_f(ob.median_sigma, 1)} sigma; "
            f"unknown {ob.unknown_frames}"
        )
    if s.links is not None:
        lk = s.links
        lines.append(
            f"Links: detected {lk.detected}/{lk.bad_link_frames} ({_f(lk.detection_pct)} %); "
            f"false reports {lk.false_reports} ({_f(lk.false_reports_per_frame, 2)} per frame)"
        )
    for note in s.notes:
        lines.append(f"note: {note}")
    return "\n".join(lines)


# -- run directory shell -------------------------------------------------------------------------------------


class _NoLabels:
    """Labels of a run without ``labels.csv``: nothing is ever faulty."""

    def faulty_at(self, t: float) -> frozenset[str]:
        return frozenset()


def read_observability(path: str | Path) -> tuple[dict[float, float], int]:
    """Read ``observability.csv`` (columns ``t,observability_sigma``; extra columns ignored).

    Returns ``({t: value}, skipped)`` where ``skipped`` counts rows that were unparseable or not finite.
    Raises :class:`ScoreInputError` when the file cannot be read or lacks a required column.
    """
    path = Path(path)
    out: dict[float, float] = {}
    skipped = 0
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = {"t", "observability_sigma"} - set(reader.fieldnames or ())
            if missing:
                raise ScoreInputError(f"{path}: missing column(s) {sorted(missing)}")
            for row in reader:
                try:
                    t = float(row["t"])
                    v = float(row["observability_sigma"])
                except (TypeError, ValueError):
                    skipped += 1
                    continue
                if not (math.isfinite(t) and math.isfinite(v)):
                    skipped += 1
                    continue
                out[t] = v
    except OSError as exc:
        raise ScoreInputError(f"cannot read {path}: {exc}") from exc
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ScoreInputError(f"{path}: not a readable CSV file: {exc}") from exc
    return out, skipped


def _read_meta(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScoreInputError(f"cannot read {path}: {exc}") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ScoreInputError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ScoreInputError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def score_run(
    run_dir: str | Path,
    frames_path: str | Path,
    sigma: float | None = None,
    *,
    bad_links: BadLinks | None = None,
    label_window_s: float | None = None,
    label_lag_s: float | None = None,
) -> Score:
    """Score ``frames.jsonl`` against the ground truth of a run directory.

    Reads ``run_dir/truth.csv`` (required), ``run_dir/labels.csv`` (when absent every frame is nominal, and a
    note says so), ``run_dir/observability.csv`` (optional, see :data:`OBSERVABILITY_FILE`) and
    ``run_dir/meta.json`` (optional: ``sigma`` in metres, used unless ``sigma`` is given, default
    :data:`DEFAULT_SIGMA_M`; ``bad_links`` as a list of node pairs, used unless ``bad_links`` is given).
    ``label_window_s`` is passed to :func:`score_frames`, and so is ``label_lag_s``, by default one round
    (``1 / round_rate_hz`` of ``meta.json``: a simulated run labels each round by the faulty set at its
    start) or 0 without one.

    Raises:
        ScoreInputError: a required file is missing or a file is malformed.
    """
    run_dir = Path(run_dir)
    frames_path = Path(frames_path)
    if not run_dir.is_dir():
        raise ScoreInputError(f"run directory {run_dir} does not exist")
    truth_path = run_dir / "truth.csv"
    if not truth_path.is_file():
        raise ScoreInputError(f"{truth_path} is missing: a run directory needs ground truth to be scored")
    if not frames_path.is_file():
        raise ScoreInputError(f"frames file {frames_path} does not exist")
    notes: list[str] = []

    meta_path = run_dir / "meta.json"
    meta = _read_meta(meta_path) if meta_path.is_file() else {}
    if sigma is None:
        raw = meta.get("sigma", DEFAULT_SIGMA_M)
        if isinstance(raw, bool) or not isinstance(raw, int | float) or not math.isfinite(raw) or raw <= 0:
            raise ScoreInputError(f"{meta_path}: 'sigma' must be a positive number of metres, got {raw!r}")
        sigma = float(raw)
        if "sigma" not in meta:
            notes.append(f"no sigma in {meta_path.name}; assumed {DEFAULT_SIGMA_M} m")
    if label_lag_s is None:
        rate = meta.get("round_rate_hz")
        if rate is None:
            label_lag_s = 0.0
        elif (
            isinstance(rate, bool)
            or not isinstance(rate, int | float)
            or not math.isfinite(rate)
            or rate <= 0
        ):
            raise ScoreInputError(f"{meta_path}: 'round_rate_hz' must be a positive number, got {rate!r}")
        else:
            label_lag_s = 1.0 / rate
    if bad_links is None and "bad_links" in meta:
        raw_links = meta["bad_links"]
        if not isinstance(raw_links, list):
            raise ScoreInputError(f"{meta_path}: 'bad_links' must be a list of node pairs, got {raw_links!r}")
        bad_links = _link_set(raw_links, f"{meta_path}: bad_links")

    labels_path = run_dir / "labels.csv"
    try:
        truth = logs.read_truth(truth_path)
        if labels_path.is_file():
            labels: LabelsLike = logs.read_labels(labels_path)
        else:
            labels = _NoLabels()
        frames = logs.read_frames(frames_path, skip_bad=True)
    except (OSError, ValueError) as exc:
        raise ScoreInputError(f"cannot score run {run_dir} with {frames_path}: {exc}") from exc
    if not labels_path.is_file():
        notes.append("no labels.csv: every frame scored as nominal")
    for name, bad in (
        (truth_path.name, truth.bad),
        (labels_path.name, getattr(labels, "bad", {})),
        (frames_path.name, frames.bad),
    ):
        if bad:
            notes.append(f"{name}: {sum(bad.values())} bad row(s) skipped ({logs.format_bad_rows(bad)})")

    observability = None
    obs_path = run_dir / OBSERVABILITY_FILE
    if obs_path.is_file():
        observability, skipped = read_observability(obs_path)
        if skipped:
            notes.append(f"{OBSERVABILITY_FILE}: {skipped} bad row(s) skipped")

    score = score_frames(
        frames,
        truth,
        labels,
        sigma,
        observability=observability,
        bad_links=bad_links,
        label_window_s=label_window_s,
        label_lag_s=label_lag_s,
    )
    return replace(score, notes=tuple(notes) + score.notes)
