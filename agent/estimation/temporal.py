"""Detection beyond one frame: per-node evidence accumulated over time (pure, sans-IO).

One frame cannot always tell a faulty node from an honest one: a node at the edge of the swarm hides most of
a common range bias by appearing farther out, and non-line-of-sight (NLOS) on a few of a node's links looks
like a small node fault. Over time the two differ, and :class:`EvidenceDetector` uses two signals.

Steps. A node fault (a broken reply timer, a wrong antenna delay) starts and ends as one step of the same
size on *all* links of the node at once, while NLOS comes and goes link by link, each link by its own
amount. Each link keeps its last :attr:`EvidenceConfig.step_history` measurements (one per measurement,
stamped with its own time: :attr:`FrameEvidence.latest`); its newest measurement is compared with a line
fitted to those older than :attr:`EvidenceConfig.step_lag_s` (a history the line does not fit, with a step
inside it, is not used). A trimmed mean of a node's innovations (links far from their median left out) over
its standard error is the node's step statistic; their spread around it, against noise and against the step
itself, tells one shared step (a node fault) from many links changing by different amounts (a robot driving
behind an obstacle). Geometry cannot hide a step, which is why steps catch faults no single frame shows. A
shared step short of the threshold is tested once more in the next frame, jointly with it
(:func:`_step_seen_twice`, the measurements the two frames share counted once). A step whose direction
geometry cannot tell, whose links spread beyond noise, and which a change of the node's own motion explains
better, alarms no one on its own (:func:`_moved`).

Levels. For faults that make no step (present from the first frame, or growing slowly), every fitted node's
common bias is tested on the frame fit's residuals over windows of :attr:`EvidenceConfig.level_windows`
frames (positions free per frame, its most deviant links left out of the fit), and on the frame's exact
node-bias refits (:attr:`FrameEvidence.hypotheses`; a refit's z in units of the pooled noise, or of the
noise the refit leaves where that is well beyond it, :data:`DIRTY_REFIT`; a node whose refit explains its
frame before any refit saw it within noise is refitted every frame, :attr:`EvidenceDetector.followed`). A
node whose tests stay beyond
:attr:`EvidenceConfig.level_threshold` (or, while none of its exact refits has been within noise for
:data:`UNBIASED_MEMORY_S`, whose exact refits' median is beyond :data:`EXACT_MEDIAN` of it; for a positive
bias a blocked robot could read, only once they have read beyond noise for longer than a blocked period,
:data:`BLOCKED_MEMORY_S`) is alarmed
when, frame by frame, one common bias explains its links better than NLOS on some of them does
(:func:`_common_bias`: robust placements against the others fitted without it, over a window twice as long
for a bias a blocked robot reads, :func:`_least_window`), and still does against the
others fitted without the strongest other candidate where that one is in NLOS on most of its links
(:func:`_long_links`: such a robot bends everyone's positions), and that bias is beyond what a module's own
antenna delay gives where none was calibrated (:data:`UNCALIBRATED_NODE_M`).

Noise, measured rather than assumed. Every statistic is scaled by what the data show: the innovation noise is
the robust spread of all links' recent innovations (so both directions of a pair averaged or not, stale or
quantised ranges, heavy tails, all calibrate themselves), and each statistic is divided by its *empirical
null* scale, ``max(1, 1.4826 median |z|)`` over the recent values of every node (Efron's empirical null): on
real links whose static multipath does not average out as white noise does, the null scale takes that into
account instead of turning it into alarms.

Release, and ends that end faults. An alarmed node leaves the fit and is placed robustly against the others
with a free bias, with its tracked bias and with bias 0: their likelihood ratio confirms a step alarm
(:attr:`EvidenceConfig.confirm`; one geometry refutes as clearly is released, and so is one it never confirms
after :attr:`EvidenceConfig.confirm_s`) and feeds a CUSUM that releases it (:attr:`EvidenceConfig.release`). A
step back (beyond :attr:`EvidenceConfig.weak_step`) that cancels at least half of the tracked bias, or of the
step that started the fault, releases it at once, and so does one short of that, beyond :data:`BACKED_STEP_Z`,
in a frame whose placements favour no bias clearly (:data:`BACKED_LLR`: a fast robot's line predictions spread
its links' innovations). A step alarm not yet confirmed whose step keeps growing while it settles, with
geometry not seeing it, is a robot's bend and is released (:func:`_grew`). A step never opens a fault when it
cancels the node's last fault (within :attr:`EvidenceConfig.step_memory_s`), or a shared step short of the
threshold that started one unseen (unless the node's level tests since refute it, :func:`_refuted`), or the
bias its recent level tests saw, or takes the node back to no bias in the others' geometry: the end of a fault
is not a new one. After a step the node's link histories restart, so that a step never sits inside them.

Links apart from nodes: every link of the fit keeps its own windowed likelihood ratio for a link bias,
``(sum r_l)^2 / (2 sigma^2 sum P_ll)``; links above :attr:`EvidenceConfig.link_threshold` are reported.
A link that steps up on its own is marked as in NLOS and left out of its nodes' level tests.

Several faults: up to ``f`` nodes may be alarmed at once, several in one frame when they step together. The
redundancy limit is ``f <= min(floor((N - 1) / 3), N - 5)`` for N nodes (:func:`max_alarms`).

A gap longer than :attr:`EvidenceConfig.max_gap_s` between frames clears the histories and windows; alarms
are kept.

The detector's state is a value: :meth:`EvidenceDetector.update` computes the next state from the last one
and the frame, and detectors of one process handed the same frame object in the same state share that
computation through the frame's memo (:attr:`FrameEvidence.memo`).
"""

from __future__ import annotations

import math
import weakref
from collections import Counter, defaultdict
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from itertools import chain

import numpy as np
from scipy.linalg import lapack

from protocol.types import natural_key

from .detect import median as _median
from .errors import EstimationError
from .pipeline import check_distances, rss_threshold
from .refine import Fit, Loss, einsum, fit, solve, upper_pairs

__all__ = [
    "AlarmedEvidence",
    "DetectorOutput",
    "EvidenceConfig",
    "EvidenceDetector",
    "FrameEvidence",
    "NodeEvidence",
    "frame_evidence",
    "max_alarms",
]


@dataclass(frozen=True)
class EvidenceConfig:
    """How evidence is accumulated. Statistics are z-like (standard normal under no fault, before the
    empirical null scale); log-likelihood ratios (LLR) are in natural units (``z^2 / 2``)."""

    step_threshold: float = 6.0
    """z of a step shared by a node's links (their trimmed mean innovation) that alarms the node."""
    step_relative_spread: float = 0.4
    """Largest robust spread of a node's link innovations, as a share of the step, for a shared step."""
    weak_step: float = 3.5
    """z of a shared step, short of :attr:`step_threshold`, that is remembered (a step back that cancels it
    within :attr:`step_memory_s` ends a fault that started unseen), and of a step back that releases an
    alarmed node when it cancels at least half of its tracked bias."""
    step_spread: float = 3.0
    """Largest robust spread of a node's link innovations around their median, in units of their noise,
    for a step to be one step of the node (a node fault moves all its links by the same amount)."""
    step_quorum: float = 0.5
    """Share of a node's links that must have a usable innovation for its step statistic (at least 4)."""
    step_lag_s: float = 0.2
    """A link's newest measurement is compared with its measurements older than this (seconds): a step
    reaches a node's links one measurement at a time, spread over one ranging period."""
    step_history: int = 12
    """Measurements of a link fitted by a line to predict its next one."""
    step_min_history: int = 4
    """Fewest measurements for a prediction."""
    step_consistency: float = 4.5
    """A link history with a point farther than this many noise units from its line is not used."""
    settle_s: float = 0.8
    """After a node's alarm or release: time during which its tracked bias grows to the full step and no
    step of it is tested; then its link histories restart after the change (seconds)."""
    level_windows: tuple[int, ...] = (1, 4, 16, 64)
    """Window lengths in frames over which a node's common bias is tested."""
    level_threshold: float = 7.0
    """z of a node's common bias, in some window, that alarms it (faults without a step)."""

    level_trim: int = 2
    """``k``: links of a node that may be biased on their own (NLOS) without making a node fault: its level
    statistic leaves out its ``k`` links of largest residual in each frame, and a level alarm needs a robust
    placement with one common bias to leave at most ``k`` links in disagreement, and one without to leave
    more."""
    level_share: float = 0.9
    """Least share of a level candidate's frames in which one common bias explains its links better than
    non-line-of-sight on some of them does, for a level alarm (:func:`_common_bias`)."""
    level_span_s: float = 1.5
    """The recent past over which a node's level tests must be persistently beyond the threshold (s)."""
    level_persistence: int = 5
    """Fewest tests of one kind beyond the threshold, with one sign, within :attr:`level_span_s` (and at
    least :attr:`level_share` of those of that kind) that make a node a level candidate."""
    release: float = 3.0
    """CUSUM level of the LLR of "bias 0" against the tracked bias at which an alarmed node is released."""
    confirm: float = 3.0
    """Frames that clearly favour the tracked bias over none (an LLR beyond :data:`CLEAR_LLR` from the
    alarmed node's placements), less those that clearly favour none, that confirm a step alarm; as many
    net frames the other way (of information at least :data:`REFUTE_INFORMATION`) refute and release it."""
    confirm_s: float = 3.0
    """A step alarm that geometry has not confirmed within this time is released (seconds): where a node can
    trade its bias for position, a step alone cannot say whether it started a fault or ended one the
    detector never saw, and an unconfirmed exclusion costs more than it saves (a bias that geometry hides
    barely bends the others' positions). The fault stays in memory, so its step back ends it."""
    release_step_cap: float = 1.0
    """Largest contribution of one frame to the release CUSUM."""
    min_release_information: float = 0.5
    """Information on an alarmed node's bias (:attr:`AlarmedEvidence.information`) below which a frame's
    release evidence is ignored: where the node can trade its bias for position, only a step back releases
    it."""
    bias_tracking: float = 0.2
    """Weight of a new frame in the tracked bias of an alarmed node while its bias grows, or while a step
    alarm's comes back down to what its placements show (0-1)."""
    step_memory_s: float = 30.0
    """How long a node's last fault is remembered: a step that cancels it within this time ends a fault
    instead of starting one (seconds)."""
    link_step: float = 4.0
    """z of a step of one link on its own that marks it as in NLOS (left out of its nodes' level tests)."""
    nlos_memory_s: float = 10.0
    """How long a link stays marked as in NLOS without a step back (seconds)."""
    link_windows: tuple[int, ...] = (1, 2, 4, 8, 16)
    """Window lengths in frames of the per-link bias test."""
    link_threshold: float = 12.5
    """LLR of a bias on one link, in some window, above which the link is reported."""
    max_gap_s: float = 1.0
    """Evidence older than this before a frame, or across a gap between frames, is discarded (seconds)."""
    max_alarms: int | None = None
    """Most nodes alarmed at once; None allows :func:`max_alarms` of the swarm size."""
    null_samples: int = 2048
    """Recent values of each statistic kept for its noise and empirical null scale."""

    def __post_init__(self) -> None:
        for name in ("level_windows", "link_windows"):
            windows = tuple(sorted({int(w) for w in getattr(self, name)}))
            if not windows or windows[0] < 1:
                raise EstimationError(
                    f"EvidenceConfig.{name} must be positive frame counts, got {getattr(self, name)}"
                )
            object.__setattr__(self, name, windows)
        positive = (
            "step_threshold",
            "step_spread",
            "step_lag_s",
            "step_consistency",
            "level_threshold",
            "release",
            "release_step_cap",
            "link_threshold",
            "max_gap_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise EstimationError(f"EvidenceConfig.{name} must be positive and finite, got {value!r}")
        for name in ("settle_s", "min_release_information", "step_memory_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise EstimationError(f"EvidenceConfig.{name} must be finite and >= 0, got {value!r}")
        if not 0.0 < self.step_quorum <= 1.0:
            raise EstimationError(f"EvidenceConfig.step_quorum must be in (0, 1], got {self.step_quorum}")
        if self.step_min_history < 2 or self.step_history < self.step_min_history:
            raise EstimationError(
                "EvidenceConfig: need 2 <= step_min_history <= step_history, got "
                f"{self.step_min_history}, {self.step_history}"
            )
        if not 0.0 < self.bias_tracking <= 1.0:
            raise EstimationError(f"EvidenceConfig.bias_tracking must be in (0, 1], got {self.bias_tracking}")
        if self.max_alarms is not None and self.max_alarms < 0:
            raise EstimationError(f"EvidenceConfig.max_alarms must be >= 0 or None, got {self.max_alarms}")
        if self.null_samples < 16:
            raise EstimationError(f"EvidenceConfig.null_samples must be >= 16, got {self.null_samples}")


def max_alarms(n: int) -> int:
    """Most simultaneously faulty nodes a swarm of ``n`` can isolate: ``min(floor((n-1)/3), n-5)``, >= 0."""
    return max(0, min((n - 1) // 3, n - 5))


# ------------------------------------------------------------------------------------------ per frame


@dataclass(frozen=True)
class NodeEvidence:
    """One frame's evidence on the links of one fitted node."""

    peers: tuple[str, ...]
    """The other end of each of the node's links in the fit."""
    residuals: np.ndarray
    """(m,) measured minus fitted range of each link, metres."""
    projection: np.ndarray
    """(m, m) block of the residual projection ``I - J J^+`` for these links (dimensionless)."""
    batch: tuple[dict, int] | None = field(default=None, compare=False, repr=False)
    """``(shared, i)``: the links of every node of its frame (``shared["rows"]``, this node's at ``i``) and
    what was computed for all of them at once (:func:`_level_frame`); None: computed node by node."""


@dataclass(frozen=True)
class AlarmedEvidence:
    """One frame's evidence on an alarmed node, placed against the fitted nodes with a bias of its own."""

    bias: float
    """Fitted range bias of the node, metres."""
    information: float
    """Information on that bias with the node's position free, ``1^T (I - U U^+) 1`` (dimensionless)."""
    position: np.ndarray
    """(2,) the node's fitted position."""
    release_llr: float = 0.0
    """Log-likelihood ratio of "bias 0" against "the tracked bias" (each with the position refitted)."""


@dataclass(frozen=True)
class FrameEvidence:
    """Everything the detector keeps from one frame."""

    nodes: dict[str, NodeEvidence]
    """Evidence on the links of every node of the fit, by node id."""
    links: dict[tuple[str, str], tuple[float, float]]
    """``(residual, projection diagonal)`` of every link of the fit, keyed by the ordered id pair."""
    alarmed: dict[str, AlarmedEvidence]
    """Evidence on every alarmed node that could be placed."""
    sigma: float
    """Range noise in metres."""
    ranges: dict[tuple[str, str], float] = field(default_factory=dict)
    """Measured range of every link of the frame (alarmed nodes' too), metres, keyed by ordered id pair."""
    latest: dict[tuple[str, str], tuple[float, float]] = field(default_factory=dict)
    """``(time, range)`` of the newest single measurement of every link (:meth:`RangeTable.latest`), keyed
    by ordered id pair; empty when not given, and the detector then takes :attr:`ranges` at the frame time."""
    positions: dict[str, np.ndarray] = field(default_factory=dict)
    """(2,) fitted position of every node of the fit, by node id."""
    hypotheses: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """Per node tested by the frame's exact node-bias test (:attr:`agent.estimation.Estimate.hypotheses`):
    its z (in units of :attr:`sigma`), fitted bias in metres, and the robust noise its refit leaves in
    metres (:attr:`agent.estimation.Estimate.hypothesis_noise`; NaN where unknown)."""
    offset: float = 0.0
    """Common range offset of the fit, metres."""
    memo: dict[tuple, object] = field(default_factory=dict, init=False, compare=False, repr=False)
    """What detectors computed from this frame, for the other detectors handed the same object (agents of
    one process sharing their frame evidence): each entry is keyed by everything it depends on (the
    detector's link histories by value, a node's evidence objects by identity, the frame time and the
    configuration), so a detector in the same state takes the result instead of computing it again.
    At most :data:`MEMO_SIZE` entries."""


def _pair_key(a: str, b: str) -> tuple[str, str]:
    return (a, b) if natural_key(a) <= natural_key(b) else (b, a)


@lru_cache(maxsize=64)
def _pair_keys(ids: tuple[str, ...]) -> tuple[tuple[tuple[str, str], ...], ...]:
    """``keys[a][b]``: :func:`_pair_key` of ``ids[a]`` and ``ids[b]`` (the same ids every frame: computed
    once)."""
    return tuple(tuple(_pair_key(a, b) for b in ids) for a in ids)


@lru_cache(maxsize=64)
def _upper_keys(ids: tuple[str, ...], ok: bytes) -> tuple[tuple[str, str], ...]:
    """The :func:`_pair_key` of each pair i < j of ``ids`` (in :func:`upper_pairs` order) where the (P,)
    boolean mask ``ok`` (its bytes) holds (the same pairs frame after frame: computed once)."""
    keys = _pair_keys(ids)
    iu, ju = upper_pairs(len(ids))
    mask = np.frombuffer(ok, dtype=bool)
    return tuple(keys[a][b] for a, b in zip(iu[mask].tolist(), ju[mask].tolist(), strict=True))


def _latest_map(
    ids: tuple[str, ...], latest: tuple[np.ndarray, np.ndarray] | None
) -> dict[tuple[str, str], tuple[float, float]]:
    """:attr:`FrameEvidence.latest` from (N, N) matrices of ranges and times."""
    if latest is None:
        return {}
    values, times = (np.asarray(a, dtype=float) for a in latest)
    n = len(ids)
    if values.shape != (n, n) or times.shape != (n, n):
        raise EstimationError(f"frame_evidence: latest {values.shape}, {times.shape} for {n} ids")
    iu, ju = upper_pairs(n)
    ok = np.isfinite(values[iu, ju]) & np.isfinite(times[iu, ju])
    a_ok, b_ok = iu[ok], ju[ok]
    pairs = zip(times[a_ok, b_ok].tolist(), values[a_ok, b_ok].tolist(), strict=True)
    return dict(zip(_upper_keys(ids, ok.tobytes()), pairs, strict=True))


def frame_evidence(
    dist: np.ndarray,
    ids: Sequence[str],
    positions: np.ndarray,
    offset: float,
    sigma: float,
    alarmed: Iterable[str] = (),
    bias_start: Mapping[str, float] | None = None,
    estimate_offset: bool = False,
    latest: tuple[np.ndarray, np.ndarray] | None = None,
    hypotheses: Mapping[str, tuple[float, float, float]] | None = None,
    fault_free: Fit | None = None,
) -> FrameEvidence:
    """One frame's evidence.

    Args:
        dist: (N, N) measured ranges in metres, NaN where missing (validated and symmetrised here, as by
            :func:`agent.estimation.pipeline.check_distances`).
        ids: N node ids.
        positions: (N, 2) positions to start from (e.g. the frame's estimate); NaN for unplaced nodes.
        offset: common range offset in metres (subtracted; re-estimated when ``estimate_offset``).
        sigma: range noise in metres.
        alarmed: nodes left out of the fit; each is placed against the others with a bias of its own.
        bias_start: each alarmed node's tracked bias (default 0): the start of its free-bias placement and
            the alternative of its release test.
        estimate_offset: whether the offset is a free parameter of the fit (the projection then also
            removes the offset direction).
        latest: ``(ranges, times)`` (N, N) of the newest single measurement of each pair
            (:meth:`agent.estimation.RangeTable.latest`), NaN where none; what step detection compares.
        hypotheses: the frame's exact node-bias tests, node -> (z, bias, noise left)
            (:attr:`FrameEvidence.hypotheses`).
        fault_free: a fit of ``dist`` with linear loss, every link, no node bias and the offset as here (free
            with ``estimate_offset``, else ``offset``), such as the estimator's
            (:attr:`agent.estimation.Estimate.fault_free`): where it fitted exactly the nodes the evidence
            fits and explains the ranges at least as well as ``positions`` do, it is the evidence's fit (the
            same problem, solved once); else the evidence fits from ``positions``.

    Raises:
        EstimationError: shapes do not match, sigma is not positive, or the ranges are unusable (negative or
            infinite; duplicate ids).
    """
    ids = tuple(ids)
    n = len(ids)
    dist = np.asarray(dist, dtype=float)
    positions = np.asarray(positions, dtype=float)
    if dist.shape != (n, n) or positions.shape != (n, 2):
        raise EstimationError(
            f"frame_evidence: dist {dist.shape} and positions {positions.shape} for {n} ids"
        )
    if not (math.isfinite(sigma) and sigma > 0):
        raise EstimationError(f"frame_evidence: sigma must be positive, got {sigma!r}")
    dist = check_distances(dist, ids)
    alarmed = set(alarmed)
    bias_start = dict(bias_start or {})
    placed = np.isfinite(positions).all(1)
    nodes = [k for k in range(n) if placed[k] and ids[k] not in alarmed]
    iu, ju = upper_pairs(n)
    ok = np.isfinite(dist[iu, ju])
    ranges = dict(zip(_upper_keys(ids, ok.tobytes()), dist[iu[ok], ju[ok]].tolist(), strict=True))
    newest = _latest_map(ids, latest)
    tested = dict(hypotheses or {})
    empty = FrameEvidence({}, {}, {}, float(sigma), ranges, newest, hypotheses=tested)
    if len(nodes) < 4:
        return empty
    known = None if estimate_offset else float(offset)
    if _fits_nodes(fault_free, nodes, known, dist, positions, offset):
        result = fault_free
    else:
        result = fit(
            dist, positions, nodes=np.array(nodes), loss=Loss.LINEAR, offset=known, max_iterations=10
        )
    pairs = result.pairs
    if len(pairs) == 0:
        return empty
    pos = result.positions
    layout = _evidence_layout(ids, np.ascontiguousarray(pairs, dtype=np.int64).tobytes(), tuple(nodes))
    diff = pos[pairs[:, 0]] - pos[pairs[:, 1]]
    length = np.sqrt(np.add.reduce(diff * diff, axis=1))  # (numpy.linalg.norm along the rows)
    unit = diff / np.maximum(length, 1e-9)[:, None]
    m = len(pairs)
    jac = np.zeros((m, 2 * len(nodes) + int(estimate_offset)))
    rows = np.arange(m)
    for cols, sign in zip(layout.columns, (1.0, -1.0), strict=True):
        jac[rows, cols] = sign * unit[:, 0]
        jac[rows, cols + 1] = sign * unit[:, 1]
    if estimate_offset:
        jac[:, -1] = 1.0
    basis = _range_basis(jac, pos[nodes])
    # the residual projection I - U U^T is needed only in the nodes' blocks and on its diagonal
    resid = result.residuals
    node_ev: dict[str, NodeEvidence] = {}
    batch: dict = {"rows": []}
    # each node's residuals and projection block, one fancy index for all the nodes with as many links
    blocks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for group, mine in layout.groups:
        near = basis[mine]  # (G, c, rank)
        group_resid = resid[mine]
        group_proj = np.eye(mine.shape[1]) - np.matmul(near, near.transpose(0, 2, 1))
        for g, k in enumerate(group):
            blocks[k] = (group_resid[g], group_proj[g])
    for k, peers in layout.peers:
        node_resid, node_proj = blocks[k]
        node_ev[ids[k]] = NodeEvidence(peers, node_resid, node_proj, (batch, len(batch["rows"])))
        batch["rows"].append((peers, node_resid, node_proj))
    projection_diagonal = (1.0 - einsum("qi,qi->q", basis, basis)).tolist()
    link_ev = dict(zip(layout.link_keys, zip(resid.tolist(), projection_diagonal, strict=True), strict=True))
    alarmed_ev: dict[str, AlarmedEvidence] = {}
    fitted_offset = result.offset
    for node in sorted(alarmed):
        if node not in ids:
            continue
        k = ids.index(node)
        start = positions[k] if placed[k] else np.nanmean(pos[nodes], axis=0)
        placed_node = _place_with_bias(
            dist[k], pos, np.array(nodes), fitted_offset, start, bias_start.get(node, 0.0), sigma
        )
        if placed_node is not None:
            alarmed_ev[node] = placed_node
    fitted = {ids[k]: pos[k].copy() for k in nodes}
    return FrameEvidence(
        node_ev, link_ev, alarmed_ev, float(sigma), ranges, newest, fitted, tested, float(fitted_offset)
    )


GAUGE_PIVOT = 1e-12
"""Smallest squared pivot, relative to the largest, of the Cholesky factor that :func:`_range_basis` takes
for full rank."""


def _range_basis(jac: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(M, r) ``B`` with ``B B^T`` the projection onto the column space of ``jac`` (M, c), the Jacobian of
    ranges over the positions ``xy`` (n, 2) of a fit (columns ``2k, 2k + 1`` per node, any further ones for
    offsets).

    Ranges do not change when the whole layout moves or turns, so those three directions ``Z`` span the
    Jacobian's null space, in closed form and orthonormal. ``J^T J + a Z Z^T`` is then positive definite
    and ``J (J^T J + a Z Z^T)^-1 J^T`` is the projection: ``B = J L^-T`` from its Cholesky factor ``L``.
    Where the geometry leaves more freedom than that (a factor pivot below :data:`GAUGE_PIVOT` of the
    largest), ``B`` is an SVD's left singular vectors above ``1e-8`` of the largest singular value.
    """
    c = jac.shape[1]
    n = len(xy)
    if n >= 2 and c >= 2 * n:
        centred = xy - xy.mean(axis=0)
        gauge = np.zeros((c, 3))
        gauge[0 : 2 * n : 2, 0] = gauge[1 : 2 * n : 2, 1] = 1.0 / math.sqrt(n)
        gauge[0 : 2 * n : 2, 2] = -centred[:, 1]
        gauge[1 : 2 * n : 2, 2] = centred[:, 0]
        turn = math.sqrt(float(np.add.reduce(centred.ravel() ** 2)))
        if turn > 0.0:
            gauge[:, 2] /= turn
            normal = jac.T @ jac
            normal += (normal.trace() / c) * (gauge @ gauge.T)
            factor, info = lapack.dpotrf(normal, lower=True, clean=True, overwrite_a=True)
            pivots = np.diagonal(factor) ** 2 if info == 0 else None
            if pivots is not None and pivots.min() > GAUGE_PIVOT * pivots.max():
                return lapack.dtrtrs(factor, jac.T, lower=True)[0].T
    u, s, _ = np.linalg.svd(jac, full_matrices=False)
    rank = int(np.sum(s > 1e-8 * max(s[0], 1e-12)))
    return u[:, :rank]


def _fits_nodes(
    result: Fit | None,
    nodes: list[int],
    known: float | None,
    dist: np.ndarray,
    positions: np.ndarray,
    offset: float,
) -> bool:
    """Whether ``result`` is a fault-free fit of exactly ``nodes`` (no node bias; with the ``known`` offset
    unless it is None) that explains ``dist`` at least as well as ``positions`` with ``offset`` do, where a
    fit of its own would start (else ``result`` sits in a poorer minimum than that start leads to)."""
    if result is None or result.biases or (known is not None and result.offset != known):
        return False
    placed = np.flatnonzero(np.isfinite(result.positions).all(1))
    if len(placed) != len(nodes) or placed.tolist() != nodes:
        return False
    a, b = result.pairs[:, 0], result.pairs[:, 1]
    diff = positions[a] - positions[b]
    start = dist[a, b] - offset - np.sqrt(np.add.reduce(diff * diff, axis=1))
    return result.rss <= float(start @ start)


@dataclass(frozen=True)
class _EvidenceLayout:
    """What a frame's evidence derives from the links and nodes of its fit alone (:func:`_evidence_layout`;
    read-only arrays)."""

    columns: tuple[np.ndarray, np.ndarray]
    """(M,) each link's first Jacobian column at its first node, and at its second."""
    groups: tuple[tuple[tuple[int, ...], np.ndarray], ...]
    """The nodes with as many links, each group with its nodes' links (G, c), in link order."""
    peers: tuple[tuple[int, tuple[str, ...]], ...]
    """Each node with links, in node order, and the other end of each of its links."""
    link_keys: tuple[tuple[str, str], ...]
    """(M,) each link's ordered id pair."""


@lru_cache(maxsize=16)
def _evidence_layout(ids: tuple[str, ...], pairs: bytes, nodes: tuple[int, ...]) -> _EvidenceLayout:
    """The :class:`_EvidenceLayout` of a fit of ``nodes`` over the links ``pairs`` ((M, 2) int64 bytes) of
    ``ids`` (the same links and nodes frame after frame: computed once)."""
    links = np.frombuffer(pairs, dtype=np.int64).reshape(-1, 2)
    local = np.zeros(len(ids), int)
    local[list(nodes)] = np.arange(len(nodes))
    columns = (2 * local[links[:, 0]], 2 * local[links[:, 1]])
    pair_list = links.tolist()
    members: dict[int, list[int]] = {}
    for q, (a, b) in enumerate(pair_list):
        members.setdefault(a, []).append(q)
        members.setdefault(b, []).append(q)
    by_count: dict[int, list[int]] = {}
    for k in nodes:
        if k in members:
            by_count.setdefault(len(members[k]), []).append(k)
    groups = tuple((tuple(group), np.array([members[k] for k in group])) for group in by_count.values())
    for array in (*columns, *(mine for _, mine in groups)):
        array.setflags(write=False)
    peers = tuple(
        (k, tuple(ids[b if a == k else a] for a, b in (pair_list[q] for q in members[k])))
        for k in nodes
        if members.get(k)
    )
    keys = _pair_keys(ids)
    return _EvidenceLayout(columns, groups, peers, tuple(keys[a][b] for a, b in pair_list))


def _gauss_newton_place(measured, anchors, x, free_bias):
    """Gauss-Newton over the position (and the bias when ``free_bias``) of one node from each of B starts
    ``x`` = (B, 3) rows (x, y, b), each start stopping on its own.

    Returns ``(cost (B,), x (B, 3), unit (B, m, 2))``: the squared residuals, the solutions and the unit
    vectors from the anchors to each solution.
    """
    x = np.array(x, dtype=float)
    size = 3 if free_bias else 2
    moving = np.ones(len(x), bool)
    for _ in range(25):
        d_vec = x[:, None, :2] - anchors[None]
        d = np.maximum(np.sqrt(einsum("bmi,bmi->bm", d_vec, d_vec)), 1e-9)
        jac = d_vec / d[..., None]
        if free_bias:
            jac = np.concatenate([jac, np.ones((*d.shape, 1))], axis=-1)
        r = measured[None] - d - x[:, 2:3]
        normal = np.matmul(jac.transpose(0, 2, 1), jac)
        normal.reshape(len(x), size * size)[:, :: size + 1] += (
            1e-12 * (np.trace(normal, axis1=1, axis2=2) + 1.0)[:, None]
        )
        step = solve(normal, einsum("bmp,bm->bp", jac, r)[..., None])[..., 0]
        step[~moving] = 0.0
        x[:, :size] += step
        moving &= np.max(np.abs(step), axis=1) >= 1e-6
        if not moving.any():
            break
    d_vec = x[:, None, :2] - anchors[None]
    d = np.maximum(np.sqrt(einsum("bmi,bmi->bm", d_vec, d_vec)), 1e-9)
    cost = np.sum((measured[None] - d - x[:, 2:3]) ** 2, axis=1)
    return cost, x, d_vec / d[..., None]


def _place_with_bias(row, pos, nodes, offset, start, bias_ref, sigma) -> AlarmedEvidence | None:
    """Place one node against fixed others with a free bias, and with the bias fixed at 0 and at
    ``bias_ref``; None with fewer than 4 ranges."""
    peers = nodes[np.isfinite(row[nodes])]
    if len(peers) < 4:
        return None
    measured = row[peers] - offset
    anchors = pos[peers]
    start = np.asarray(start, float)
    biases = sorted({float(bias_ref), 0.0})
    cost, xs, units = _gauss_newton_place(measured, anchors, [[*start, b] for b in biases], True)
    best = int(np.argmin(cost))
    x, unit = xs[best], units[best]
    if not np.isfinite(x).all():
        return None
    # Robustly (Tukey's biweight from the least-squares solution): NLOS on a few of the node's links must
    # neither confirm a bias it does not have nor hold one it no longer has.
    x, r = _tukey_place(measured, anchors, x, True, sigma)
    if not np.isfinite(x).all():
        return None
    inlier = np.abs(r) < TUKEY_C * sigma
    # The bias fixed at the tracked value and at 0, each from the start and from the free solution.
    # (one batch of the four placements: each row as :func:`_tukey_place` computes it on its own)
    tried = (float(bias_ref), 0.0)
    _, r_fixed = _tukey_place_rows(
        measured, anchors, np.array([[*p, b] for b in tried for p in (start, x[:2])]), sigma
    )
    costs = _tukey_costs(r_fixed, sigma).tolist()
    fixed = {b: min(costs[2 * i], costs[2 * i + 1]) for i, b in enumerate(tried)}
    release = (fixed[float(bias_ref)] - fixed[0.0]) / sigma**2
    d_vec = x[:2] - anchors[inlier]
    unit = d_vec / np.maximum(np.linalg.norm(d_vec, axis=1), 1e-9)[:, None]
    ones = np.ones(int(inlier.sum()))
    info = 0.0
    if len(ones) >= 3:
        q, _ = np.linalg.qr(unit)
        info = float(ones @ ones - np.sum((q.T @ ones) ** 2))
    return AlarmedEvidence(float(x[2]), max(info, 0.0), x[:2].copy(), float(release))


def _tukey_costs(r: np.ndarray, sigma: float) -> np.ndarray:
    """Tukey's biweight loss of each row of residuals ``r`` (B, m), ``sum rho(r)`` (``rho(r) ~ r^2 / 2`` for
    small ``r``)."""
    c = TUKEY_C * sigma
    u = np.minimum((r / c) ** 2, 1.0)
    return np.sum(c * c / 6.0 * (1.0 - (1.0 - u) ** 3), axis=-1)


# --------------------------------------------------------------------------------- noise and null scales

NULL_MIN_SAMPLES = 64
"""Fewest recent values of a statistic before its empirical null scale is used (1 until then)."""

PREVIOUS_FRAMES = 8
"""Frames kept for :func:`_before`."""


def _before(frames: Sequence[FrameEvidence], t: float) -> FrameEvidence | None:
    """The newest of ``frames`` whose ranges all precede ``t`` (its newest measurement, or its time), so that
    its fit holds no part of a step that started after ``t``; None when none does."""
    for ev in reversed(frames):
        newest = max((tv[0] for tv in ev.latest.values()), default=None)
        if newest is not None and newest <= t:
            return ev
    return None


CLEAR_LLR = 2.0
"""A frame's LLR between the tracked bias and none that counts for or against an alarm's confirmation."""

REFUTE_INFORMATION = 0.1
"""Least information on an alarmed node's bias (:attr:`AlarmedEvidence.information`) of a frame that counts
against an unconfirmed step alarm: with less, the node's placements with the tracked bias and with none
differ by how far the node moves, not by what its links say (a +3 m fault whose node kept 0.01-0.02 favoured
none by an LLR of 10)."""

SIGMA_FRAMES = 256
"""Recent frames whose fit noise is pooled (median) into the noise of the level and release tests."""

_EMPTY = np.zeros(0)


def _push(ring: np.ndarray, values: np.ndarray, capacity: int) -> np.ndarray:
    """The newest ``capacity`` values of ``ring`` followed by ``values`` (a new array)."""
    if not len(values):
        return ring
    out = np.concatenate([ring, np.asarray(values, dtype=float)])
    return out[-capacity:] if len(out) > capacity else out


def _null_scale(ring: np.ndarray) -> float:
    """Empirical null scale of a z-like statistic: ``max(1, 1.4826 median |z|)`` over its recent values."""
    if len(ring) < NULL_MIN_SAMPLES:
        return 1.0
    return max(1.0, 1.4826 * _median(np.abs(ring)))


def _spread(ring: np.ndarray, fallback: float) -> float:
    """Robust standard deviation ``1.4826 median |x|`` of recent zero-mean values, or ``fallback``."""
    if len(ring) < NULL_MIN_SAMPLES:
        return fallback
    return 1.4826 * _median(np.abs(ring))


# ------------------------------------------------------------------------------------------ link histories


@dataclass(frozen=True)
class _Links:
    """Measurement histories of the links, newest last, as (L, H) arrays (NaN where empty); a value."""

    keys: tuple[tuple[str, str], ...] = ()
    index: Mapping[tuple[str, str], int] = field(default_factory=dict)
    t: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    v: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))

    def recorded(
        self, t_frame: float, evidence: FrameEvidence, depth: int
    ) -> tuple[_Links, np.ndarray, np.ndarray]:
        """The histories with the frame's new measurements appended, the rows of the frame's links, and
        which of those rows got a new measurement.

        A link's measurement is new when it is later than the link's newest (with no
        :attr:`FrameEvidence.latest`, when the frame's range differs from the newest, stamped ``t_frame``).
        """
        items = evidence.latest or evidence.ranges
        keys, index, t, v = self.keys, self.index, self.t, self.v
        if t.shape[1] != depth:
            keys, index, t, v = (), {}, np.zeros((0, depth)), np.zeros((0, depth))
        added = [key for key in items if key not in index]
        if added:
            index = dict(index)
            for key in added:
                index[key] = len(index)
            keys = keys + tuple(added)
            t = np.vstack([t, np.full((len(added), depth), np.nan)])
            v = np.vstack([v, np.full((len(added), depth), np.nan)])
        if not items:
            return _Links(keys, index, t, v), np.zeros(0, int), np.zeros(0, bool)
        count = len(items)
        rows = np.fromiter(map(index.__getitem__, items), int, count)
        if evidence.latest:
            tv = np.fromiter(chain.from_iterable(evidence.latest.values()), float, 2 * count).reshape(
                count, 2
            )
            tn, vn = tv[:, 0], tv[:, 1]
        else:
            tn, vn = np.full(count, t_frame), np.fromiter(evidence.ranges.values(), float, count)
        last_t, last_v = t[rows, -1], v[rows, -1]
        # NaN (empty) counts as older
        new = ~(tn <= last_t) if evidence.latest else ~(vn == last_v)
        fresh = rows[new]
        if len(fresh):
            t, v = t.copy(), v.copy()
            t[fresh, :-1] = t[fresh, 1:]
            v[fresh, :-1] = v[fresh, 1:]
            t[fresh, -1] = tn[new]
            v[fresh, -1] = vn[new]
        return _Links(keys, index, t, v), rows, new

    def restarted(self, rows: np.ndarray, before: float) -> _Links:
        """The histories with the measurements of ``rows`` up to ``before`` dropped."""
        if not len(rows):
            return self
        t, v = self.t.copy(), self.v.copy()
        old = np.zeros(t.shape, bool)
        old[rows] = t[rows] <= before
        t[old] = np.nan
        v[old] = np.nan
        return _Links(self.keys, self.index, t, v)

    def rows_of(self, node: str, without: Collection[str] = ()) -> np.ndarray:
        """Rows of the links of ``node``, less its links to the nodes ``without``."""
        ends = [(k, b if a == node else a) for k, (a, b) in enumerate(self.keys) if node in (a, b)]
        return np.array([k for k, other in ends if other not in without], dtype=int)


@dataclass(frozen=True)
class _Innovations:
    """One frame's innovations of the links it tested."""

    rows: np.ndarray
    """(T,) link rows tested."""
    innovation: np.ndarray
    """(T,) newest measurement minus its prediction, metres."""
    factor: np.ndarray
    """(T,) variance of each innovation in units of the noise variance."""


def _innovations(
    links: _Links, rows: np.ndarray, cutoff: np.ndarray, t_frame: float, config: EvidenceConfig, noise: float
) -> _Innovations:
    """Innovations of the links ``rows`` whose newest measurement is at most :attr:`step_lag_s` old: that
    measurement minus a line fitted to the link's last measurements up to ``cutoff`` (per row), for links
    with enough history that the line fits (no point beyond :attr:`step_consistency` noise units)."""
    t_all, v_all = links.t[rows], links.v[rows]
    t_new, v_new = t_all[:, -1], v_all[:, -1]
    tested = t_new >= t_frame - config.step_lag_s
    mask = np.isfinite(t_all) & (t_all <= cutoff[:, None])
    mask[:, -1] = False
    rank = np.cumsum(mask[:, ::-1], axis=1)[:, ::-1]
    use = mask & (rank <= config.step_history)
    count = use.sum(1)
    ok = tested & (count >= config.step_min_history)
    if not ok.any():
        return _Innovations(np.zeros(0, int), _EMPTY, _EMPTY)
    every = bool(ok.all())  # (the usual frame: every link tested)
    if every:
        count = count.astype(float)
    else:
        t_all, v_all, use, count = t_all[ok], v_all[ok], use[ok], count[ok].astype(float)
        t_new, v_new = t_new[ok], v_new[ok]
    dt = np.where(use, t_all - t_new[:, None], 0.0)
    values = np.where(use, v_all, 0.0)
    t_mean = dt.sum(1) / count
    v_mean = values.sum(1) / count
    dev = np.where(use, dt - t_mean[:, None], 0.0)
    s_tt = (dev * dev).sum(1)
    s_tv = (dev * np.where(use, values - v_mean[:, None], 0.0)).sum(1)
    flat = s_tt <= 1e-12
    slope = np.where(flat, 0.0, s_tv / np.where(flat, 1.0, s_tt))
    fitted = v_mean[:, None] + slope[:, None] * dev
    misfit = np.abs(np.where(use, values - fitted, 0.0)).max(1)
    predicted = v_mean - slope * t_mean
    factor = 1.0 + 1.0 / count + np.where(flat, 0.0, t_mean**2 / np.where(flat, 1.0, s_tt))
    good = misfit <= config.step_consistency * noise
    return _Innovations((rows if every else rows[ok])[good], (v_new - predicted)[good], factor[good])


@dataclass(frozen=True)
class _Step:
    """A node's step statistic in one frame."""

    z: float
    """:attr:`size` over its standard error (before the empirical null scale)."""
    size: float
    """Trimmed mean of the node's link innovations (a fifth off each end), metres."""
    spread: float
    """Robust spread of the innovations around their median, in noise units."""
    spread_m: float
    """The same in metres."""
    links: int
    """Innovations it is over."""
    median: float
    """Median innovation, metres."""
    factor: float = 1.0
    """Mean variance of its innovations in units of the noise variance (:attr:`_Innovations.factor`)."""


def _node_steps(
    links: _Links, innov: _Innovations, degree: Mapping[str, int], noise: float, config: EvidenceConfig
) -> dict[str, _Step]:
    """Per node with a quorum of tested links: its step statistic."""
    per_node: defaultdict[str, list[int]] = defaultdict(list)
    keys = links.keys
    for i, row in enumerate(innov.rows.tolist()):
        a, b = keys[row]
        per_node[a].append(i)
        per_node[b].append(i)
    # the nodes with a quorum, by link count: each count's nodes as one (nodes, count) batch, row by row the
    # same sorts and sums as one node's
    by_count: dict[int, list[str]] = {}
    for node, members in per_node.items():
        count = len(members)
        if count >= max(4, math.ceil(config.step_quorum * degree.get(node, count))):
            by_count.setdefault(count, []).append(node)
    found: dict[str, _Step] = {}
    for count, group in by_count.items():
        index = np.array([per_node[node] for node in group])
        values = innov.innovation[index]
        values.sort(axis=1)
        factors = (innov.factor[index].sum(axis=1) / count).tolist()  # (the mean, without its overhead)
        medians = _sorted_medians(values)
        deviations = np.abs(values - np.array(medians)[:, None])
        deviations.sort(axis=1)
        spreads = _sorted_medians(deviations)
        # A trimmed mean (a fifth of the links off each end: NLOS switching on one or two of them, or
        # another node's step on one) is nearly as efficient as the mean and as robust as the median. Of
        # its middle links, those farther from the median than noise reaches (:data:`STEP_OUTLIER`) are
        # left out as well: a robot that goes behind an obstacle steps a few links by a little and one or
        # two by much, which a fifth trimmed off each end of a few links does not take off.
        cut = count // 5
        units = noise * np.sqrt(factors)
        middle = values[:, cut : count - cut]
        near = np.abs(middle - np.array(medians)[:, None]) <= STEP_OUTLIER * units[:, None]
        kept = np.maximum(near.sum(axis=1), 1)
        sizes = ((middle * near).sum(axis=1) / kept).tolist()
        for node, factor, unit, median, deviation, size, used in zip(
            group, factors, units.tolist(), medians, spreads, sizes, kept.tolist(), strict=True
        ):
            spread = 1.4826 * deviation / unit
            z = size / (TRIMMED_MEAN_SPREAD * unit / math.sqrt(used))
            found[node] = _Step(z, size, spread, spread * unit, count, median, factor)
    return {node: found[node] for node in per_node if node in found}


def _sorted_medians(values: np.ndarray) -> list[float]:
    """The median of each row of ``values`` (B, m), sorted along its rows (the middle one, or the mean of
    the middle two: what :func:`numpy.median` computes, without its overhead on a few values)."""
    half = values.shape[1] // 2
    if values.shape[1] % 2:
        return values[:, half].tolist()
    return ((values[:, half - 1] + values[:, half]) / 2.0).tolist()


def _steps_without(
    links: _Links,
    innov: _Innovations,
    degree: Mapping[str, int],
    noise: float,
    config: EvidenceConfig,
    node: str,
    others: set[str],
) -> _Step | None:
    """``node``'s step statistic (:func:`_node_steps`) without its links to ``others``."""
    keys = links.keys
    mine = [i for i, row in enumerate(innov.rows.tolist()) if node in keys[row]]
    apart = set(links.rows_of(node, others).tolist())
    kept = np.array([i for i in mine if int(innov.rows[i]) in apart], dtype=int)
    subset = _Innovations(innov.rows[kept], innov.innovation[kept], innov.factor[kept])
    fewer = {node: degree.get(node, len(mine)) - (len(mine) - len(kept))}
    return _node_steps(links, subset, fewer, noise, config).get(node)


def _shared(step: _Step, cfg: EvidenceConfig, onset: bool = True) -> bool:
    """Whether a node's step is one step of all its links: their innovations spread around the step by
    no more than noise (:attr:`EvidenceConfig.step_spread`) and by little against the step itself
    (:attr:`EvidenceConfig.step_relative_spread`; links of a robot driving behind an obstacle change by
    amounts as different as NLOS biases are). A step back (not ``onset``) may spread by more than noise
    when little against itself: a fault of a few metres ends most where it had clipped short ranges."""
    uneven = step.spread_m > cfg.step_relative_spread * abs(step.size)
    if step.spread > cfg.step_spread and (onset or uneven):
        return False
    # the median with it (a trimmed mean that two large NLOS changes carry is no step of the node's)
    if onset and (step.median * step.size <= 0.0 or abs(step.median) < 0.5 * abs(step.size)):
        return False
    # (beyond noise as well: a small step's links spread by noise alone)
    return not (onset and uneven and step.spread > RELATIVE_SPREAD_FLOOR)


RELATIVE_SPREAD_FLOOR = 1.2
"""Spread of a step's links in noise units below which :attr:`EvidenceConfig.step_relative_spread` is not
applied (noise alone spreads them that much)."""


STEP_OUTLIER = 4.0
"""Noise units from the median of a node's link innovations beyond which a link is not part of its step
(:func:`_node_steps`)."""


TRIMMED_MEAN_SPREAD = 1.1
"""Standard error of :func:`_node_steps`' trimmed mean over that of a plain mean of as many values (its
asymptotic efficiency for a fifth trimmed off each end of normal values is about 0.8-0.9)."""


# ------------------------------------------------------------------------------------------------- levels


@dataclass(frozen=True)
class _Level:
    """A node's common-bias statistic over its strongest window."""

    z: float
    """Null-scaled z (signed)."""
    bias: float
    """Common bias over that window, metres."""
    window: int
    """Frames in that window."""


@dataclass(frozen=True)
class _LevelFrame:
    """One frame's evidence on a node's common bias, with its most deviant links left out of the fit."""

    peers: tuple[str, ...]
    """The other end of each of the node's links."""
    residuals: np.ndarray
    """(m,) residuals of the node's links as a fit without the left-out links would leave them (0 on
    those)."""
    projection: np.ndarray
    """(m, m) residual projection of the kept links with the left-out ones out of the fit (0 rows and
    columns for those)."""
    score: float
    """``sum r`` over the kept links, metres."""
    info: float
    """``1^T P 1`` over the kept links."""


def _level_frame(ev: NodeEvidence, trim: int, marked: frozenset[str] = frozenset()) -> _LevelFrame:
    """The node's evidence with the links to ``marked`` peers (links in NLOS, seen by their own step) and
    then its links of largest standardised residual, up to :attr:`EvidenceConfig.level_trim` in all, left
    out: NLOS on one or two links, or a step that reached one link first, is no common bias. Least squares
    spreads such a link's error over the others; leaving it out of the fit (the linearised refit
    ``r_K - P_KD P_DD^-1 r_D``, with ``P_KK - P_KD P_DD^-1 P_DK`` for the kept links' projection) takes that
    back. At least 4 links are kept.

    A node of a frame's evidence without marked links takes its result from one batch over every node of
    the frame with as many links (:func:`_level_frames`, the same arithmetic row by row)."""
    if not marked and ev.batch is not None:
        shared, i = ev.batch
        done = shared.get(("level", trim))
        if done is None:
            done = shared[("level", trim)] = _level_frames(shared["rows"], trim)
        if done[i] is not None:
            return done[i]
    r, p = ev.residuals, ev.projection
    m = len(r)
    spread = np.sqrt(np.maximum(np.diag(p), 1e-12))
    order = np.argsort(-np.abs(r) / spread)
    first = [i for i, peer in enumerate(ev.peers) if peer in marked] if marked else []
    rest = [i for i in order.tolist() if i not in first] if first else order.tolist()
    k = max(0, min(max(trim, len(first)), m - 4))
    drop = np.array((first + rest)[:k], dtype=int)
    if not k:
        return _LevelFrame(ev.peers, r, p, float(r.sum()), float(p.sum()))
    keep = np.ones(m, bool)
    keep[drop] = False
    kept = np.flatnonzero(keep)
    p_dd = p[drop[:, None], drop]
    p_kd = p[kept[:, None], drop]
    try:
        gain = solve(p_dd + 1e-12 * np.eye(k), p_kd.T).T  # P_KD P_DD^-1
    except np.linalg.LinAlgError:
        gain = np.zeros((len(kept), k))
    residuals = np.zeros(m)
    residuals[kept] = r[kept] - gain @ r[drop]
    projection = np.zeros((m, m))
    projection[kept[:, None], kept] = p[kept[:, None], kept] - gain @ p_kd.T
    return _LevelFrame(ev.peers, residuals, projection, float(residuals.sum()), float(projection.sum()))


def _level_frames(
    rows: Sequence[tuple[tuple[str, ...], np.ndarray, np.ndarray]],
    trim: int,
    marked: Sequence[frozenset[str]] | None = None,
) -> list[_LevelFrame | None]:
    """:func:`_level_frame` for each of ``rows`` (peers, residuals, projection), with the links to its
    ``marked`` peers (default none): the nodes with as many links and as many left out as one batch (per
    row the same sort, solve and products, bit for bit); None where a node is left to itself (alone with
    its link count, nothing to leave out, a singular block)."""
    firsts = [
        [i for i, peer in enumerate(row[0]) if peer in found] if found else []
        for row, found in zip(rows, marked if marked is not None else [frozenset()] * len(rows), strict=True)
    ]
    groups: dict[tuple[int, int], list[int]] = {}
    for i, (_, residuals, _) in enumerate(rows):
        m = len(residuals)
        groups.setdefault((m, max(0, min(max(trim, len(firsts[i])), m - 4))), []).append(i)
    out: list[_LevelFrame | None] = [None] * len(rows)
    for (m, k), members in groups.items():
        if not k or len(members) < 2:
            continue
        r = np.stack([rows[i][1] for i in members])
        p = np.stack([rows[i][2] for i in members])
        b = len(members)
        spread = np.sqrt(np.maximum(np.diagonal(p, axis1=1, axis2=2), 1e-12))
        order = np.argsort(-np.abs(r) / spread, axis=1)
        if any(firsts[i] for i in members):  # the marked links first, then the largest of the others
            drop = np.array(
                [
                    (firsts[i] + [j for j in ranked if j not in firsts[i]])[:k]
                    for i, ranked in zip(members, order.tolist(), strict=True)
                ]
            )
        else:
            drop = order[:, :k]
        line = np.arange(b)[:, None]
        keep = np.ones((b, m), bool)
        keep[line, drop] = False
        kept = np.nonzero(keep)[1].reshape(b, m - k)
        block = np.arange(b)[:, None, None]
        p_dd = p[block, drop[:, :, None], drop[:, None, :]]
        p_kd = p[block, kept[:, :, None], drop[:, None, :]]
        try:
            gain = solve(p_dd + 1e-12 * np.eye(k), p_kd.transpose(0, 2, 1)).transpose(0, 2, 1)
        except np.linalg.LinAlgError:
            continue
        residuals = np.zeros((b, m))
        residuals[line, kept] = r[line, kept] - np.matmul(gain, r[line, drop][..., None])[..., 0]
        projection = np.zeros((b, m, m))
        inner = (block, kept[:, :, None], kept[:, None, :])
        projection[inner] = p[inner] - np.matmul(gain, p_kd.transpose(0, 2, 1))
        scores = residuals.sum(axis=1).tolist()
        infos = projection.reshape(b, m * m).sum(axis=1).tolist()
        for j, i in enumerate(members):
            out[i] = _LevelFrame(rows[i][0], residuals[j], projection[j], scores[j], infos[j])
    return out


def _level_sums(scores: tuple[float, ...], infos: tuple[float, ...], window: int) -> tuple[float, float]:
    """``(sum 1^T r, sum 1^T P 1)`` over the kept links of the newest ``window`` frames, from each frame's
    :attr:`_LevelFrame.score` and :attr:`_LevelFrame.info` (oldest first)."""
    return sum(scores[-window:]), sum(infos[-window:])


TUKEY_C = 4.685
"""Tukey biweight constant of the robust placement, in noise units (95 % efficiency under normal noise)."""

INLIER = 3.0
"""A link whose residual is within this many noise units of a robust placement agrees with it."""


def _tukey_place(
    measured: np.ndarray, anchors: np.ndarray, start: np.ndarray, free_bias: bool, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Robust placement of one node against fixed ``anchors`` (m, 2) by iteratively reweighted
    Gauss-Newton with Tukey's biweight: its position and, with ``free_bias``, a range bias on all its links
    (``start`` (3,): x, y and the bias, fixed when not free). The first iterations are plain least squares
    (a start far from the solution leaves every residual beyond the biweight's reach). Returns the solution
    and the residuals."""
    x = np.array(start, dtype=float)
    size = 3 if free_bias else 2
    scale = TUKEY_C * sigma
    # Augmented Jacobian [d/dx, d/dy, (d/dbias), residual]: one product gives J^T W J and J^T W r.
    aug = np.ones((len(measured), size + 1))
    for iteration in range(30):
        d_vec = x[:2] - anchors
        d = np.maximum(np.sqrt(einsum("mi,mi->m", d_vec, d_vec)), 1e-9)
        r = measured - d - x[2]
        robust = iteration >= 5  # (before: unit weights, which change no product)
        if robust:
            u = r / scale
            w = np.maximum(1.0 - u * u, 0.0) ** 2  # (1 - u^2)^2 inside |u| < 1, else 0
        if (np.count_nonzero(w) if robust else len(r)) <= size:
            break
        np.divide(d_vec, d[:, None], out=aug[:, :2])
        aug[:, size] = r
        jac = aug[:, :size]
        product = ((w[:, None] * jac if robust else jac).T @ aug).tolist()  # (size, size + 1)
        step = _solve_regularised(product)
        x[:size] += step
        if robust and max(abs(v) for v in step) < 1e-6:
            break
    d = np.maximum(np.linalg.norm(x[:2] - anchors, axis=1), 1e-9)
    return x, measured - d - x[2]


def _solve_regularised(product: list[list[float]]) -> list[float]:
    """The solution of ``(N + 1e-9 (tr N + 1) I) s = b`` for the augmented rows ``[N | b]`` of a symmetric
    positive semi-definite 2x2 or 3x3 ``N`` (the regularised matrix is positive definite), by cofactors."""
    if len(product) == 2:
        (a, b, u), (c, d, v) = product
        eps = 1e-9 * (a + d + 1.0)
        a += eps
        d += eps
        det = a * d - b * c
        return [(d * u - b * v) / det, (a * v - c * u) / det]
    (a, b, c, u), (d, e, f, v), (g, h, i, w) = product
    eps = 1e-9 * (a + e + i + 1.0)
    a += eps
    e += eps
    i += eps
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b * c1 + c * c2
    return [
        (u * c0 + v * (c * h - b * i) + w * (b * f - c * e)) / det,
        (u * c1 + v * (a * i - c * g) + w * (c * d - a * f)) / det,
        (u * c2 + v * (b * g - a * h) + w * (a * e - b * d)) / det,
    ]


def _tukey_place_rows(
    measured: np.ndarray, anchors: np.ndarray, starts: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_tukey_place` with the bias fixed, from each of the B ``starts`` (B, 3) at once: the same
    iterations, each row stopping where it would stop on its own. Returns the solutions (B, 3) and the
    residuals (B, m)."""
    x = np.array(starts, dtype=float)
    scale = TUKEY_C * sigma
    moving = [True] * len(x)
    # Augmented Jacobian [d/dx, d/dy, residual]: one product gives J^T W J and J^T W r. Every start is
    # computed on every iteration (the batch is small); only those still moving take their step, each
    # row's 2x2 system solved on its own.
    aug = np.empty((len(x), len(measured), 3))
    for iteration in range(30):
        d_vec = x[:, None, :2] - anchors[None]
        d = np.maximum(np.sqrt(einsum("bmi,bmi->bm", d_vec, d_vec)), 1e-9)
        r = measured[None] - d - x[:, 2:3]
        robust = iteration >= 5  # (before: unit weights, which change no product)
        if robust:
            u = r / scale
            uu = u * u
            w = np.maximum(1.0 - uu, 0.0) ** 2  # (1 - u^2)^2 inside |u| < 1, else 0
            counts = (uu < 1.0).sum(axis=1).tolist()  # the nonzero weights
            moving = [live and count > 2 for live, count in zip(moving, counts, strict=True)]
        elif len(measured) <= 2:
            break
        if not any(moving):
            break
        np.divide(d_vec, d[..., None], out=aug[..., :2])
        aug[..., 2] = r
        left = (aug[..., :2] * w[..., None] if robust else aug[..., :2]).transpose(0, 2, 1)
        product = np.matmul(left, aug).reshape(-1, 6).tolist()  # (B, 2, 3): J^T W J | J^T W r
        steps = []
        for k, flat in enumerate(product):
            if not moving[k]:
                steps.append((0.0, 0.0))
                continue
            s0, s1 = _solve_regularised([flat[:3], flat[3:]])
            steps.append((s0, s1))
            if robust and max(abs(s0), abs(s1)) < 1e-6:
                moving[k] = False
        x[:, :2] += steps
    d = np.maximum(np.linalg.norm(x[:, None, :2] - anchors[None], axis=-1), 1e-9)
    return x, measured[None] - d - x[:, 2:3]


MAX_PLACEMENT_PAIRS = 120
"""Most link pairs whose circle intersections are tried as a node's position (:func:`_place_frames`)."""


def _placement_pairs(m: int) -> np.ndarray:
    """(P, 2) pairs of link indices tried by :func:`_place_frames`: all pairs, or a fixed selection of
    :data:`MAX_PLACEMENT_PAIRS` of them."""
    iu, ju = np.triu_indices(m, 1)
    pairs = np.column_stack([iu, ju])
    if len(pairs) > MAX_PLACEMENT_PAIRS:
        pick = np.random.default_rng(m).choice(len(pairs), MAX_PLACEMENT_PAIRS, replace=False)
        pairs = pairs[np.sort(pick)]
    return pairs


def _place_frames(
    measured: np.ndarray,
    anchors: np.ndarray,
    mask: np.ndarray,
    bias: float,
    sigma: float,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Robust placement of one node in W frames at once, its bias fixed at ``bias``: ``measured`` (W, m),
    ``anchors`` (W, m, 2), ``mask`` (W, m) the links present. In each frame every pair of links gives the
    intersections of their two circles (the nearest points where they do not meet), and ``start`` (W, 2)
    when given, are candidates; the one of least robust cost (squared residuals in units of
    :data:`INLIER` noise units, each capped at 1) is refined by least squares on the links that agree with
    it. A few large NLOS errors cannot pull it, as they pull a
    least-squares start. Returns the residuals (W, m) of every present link, NaN where a link is absent,
    and the positions (W, 2)."""
    w_count, m = mask.shape
    radius = np.where(mask, measured - bias, 0.0)
    pairs = _placement_pairs(m)
    j, k = pairs[:, 0], pairs[:, 1]
    c1, c2 = anchors[:, j], anchors[:, k]  # (W, P, 2)
    r1, r2 = np.maximum(radius[:, j], 0.0), np.maximum(radius[:, k], 0.0)
    delta = c2 - c1
    d = np.maximum(np.linalg.norm(delta, axis=-1), 1e-9)
    along = (r1**2 - r2**2 + d**2) / (2.0 * d)
    height = np.sqrt(np.maximum(r1**2 - along**2, 0.0))
    unit = delta / d[..., None]
    normal = np.stack([-unit[..., 1], unit[..., 0]], axis=-1)
    base = c1 + along[..., None] * unit
    parts = [base + height[..., None] * normal, base - height[..., None] * normal]
    usable = [mask[:, j] & mask[:, k]] * 2
    if start is not None:
        parts.append(np.asarray(start, dtype=float)[:, None, :])
        usable.append(np.ones((w_count, 1), bool))
    candidates = np.concatenate(parts, axis=1)  # (W, 2P [+ 1], 2)
    usable_all = np.concatenate(usable, axis=1)
    gap = np.linalg.norm(candidates[:, :, None, :] - anchors[:, None, :, :], axis=-1)  # (W, 2P, m)
    resid = radius[:, None, :] - gap
    inside = (np.abs(resid) <= INLIER * sigma) & mask[:, None, :]
    # the candidate of least robust cost: each link's squared residual in units of the inlier band, capped
    cost = np.where(mask[:, None, :], np.minimum((resid / (INLIER * sigma)) ** 2, 1.0), 0.0).sum(-1)
    cost = np.where(usable_all, cost, np.inf)
    best = np.argmin(cost, axis=1) if w_count else np.zeros(0, int)
    rows = np.arange(w_count)
    x = candidates[rows, best]
    used = inside[rows, best]
    used = np.where(used.sum(1, keepdims=True) >= 3, used, mask)
    for iteration in range(12):
        if iteration in (4, 8):
            # the links within 2.5 noise units of the refined placement (a moderate NLOS error that the
            # candidate's wider band took in no longer pulls it)
            dd = np.maximum(np.linalg.norm(x[:, None, :] - anchors, axis=-1), 1e-9)
            closer = mask & (np.abs(radius - dd) <= 2.5 * sigma)
            used = np.where(closer.sum(1, keepdims=True) >= 3, closer, used)
        d_vec = x[:, None, :] - anchors
        dd = np.maximum(np.sqrt(einsum("wmi,wmi->wm", d_vec, d_vec)), 1e-9)
        r = radius - dd
        wt = used.astype(float)
        jac = d_vec / dd[..., None]
        normal_eq = einsum("wmi,wm,wmj->wij", jac, wt, jac)
        normal_eq[:, [0, 1], [0, 1]] += 1e-9 * (np.trace(normal_eq, axis1=1, axis2=2) + 1.0)[:, None]
        step = solve(normal_eq, einsum("wmi,wm->wi", jac, wt * r)[..., None])[..., 0]
        x += step
    dd = np.maximum(np.linalg.norm(x[:, None, :] - anchors, axis=-1), 1e-9)
    return np.where(mask, radius - dd, np.nan), x


def _window_rows(
    frames: Sequence[_Apart], node: str, marked: frozenset[str] = frozenset()
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """A node's newest single measurements (less the offset) to the others over ``frames``, with the
    others' positions fitted without it and its own fitted position: ``(measured (W, m), anchors (W, m, 2),
    mask (W, m), start (W, 2))`` over the union of its peers; None when it was in no fit."""
    used = [f for f in frames if f.node == node and node in f.evidence.positions]
    if not used:
        return None
    peers = sorted({p for f in used for p in f.others if p not in marked})
    w, m = len(used), len(peers)
    measured = np.zeros((w, m))
    anchors = np.zeros((w, m, 2))
    mask = np.zeros((w, m), bool)
    start = np.array([f.evidence.positions[node] for f in used])
    for f, apart in enumerate(used):
        ev = apart.evidence
        for j, other in enumerate(peers):
            p = apart.others.get(other)
            if p is None:
                continue
            key = _pair_key(node, other)
            if ev.latest:
                found = ev.latest.get(key)
                value = None if found is None else found[1]
            else:
                value = ev.ranges.get(key)
            if value is None:
                continue
            measured[f, j] = value - ev.offset
            anchors[f, j] = p
            mask[f, j] = True
    return measured, anchors, mask, start


@dataclass(frozen=True)
class _Apart:
    """One frame of a level candidate: the others' positions fitted without it."""

    node: str
    evidence: FrameEvidence
    others: Mapping[str, np.ndarray]
    """(2,) position of every other fitted node, fitted without the candidate's links."""
    evidence_t: float = 0.0
    """The frame's time."""


def _fit_without(evidence: FrameEvidence, node: str, t: float = 0.0, also: Iterable[str] = ()) -> _Apart:
    """The others' positions of the frame fitted again without ``node`` (a faulty node in the fit bends
    everyone's positions; its own placement is judged against positions it did not bend), and without the
    nodes ``also``."""
    left_out = {node, *also}
    others = [k for k in evidence.positions if k not in left_out]
    index = {k: i for i, k in enumerate(others)}
    n = len(others)
    dist = np.full((n, n), np.nan)
    np.fill_diagonal(dist, 0.0)
    for (a, b), value in evidence.ranges.items():
        i, j = index.get(a), index.get(b)
        if i is not None and j is not None:
            dist[i, j] = dist[j, i] = value
    start = np.array([evidence.positions[k] for k in others])
    if n < 3:
        return _Apart(node, evidence, dict(zip(others, start, strict=True)), t)
    result = fit(dist, start, loss=Loss.LINEAR, offset=evidence.offset, max_iterations=5)
    return _Apart(node, evidence, {k: result.positions[i] for i, k in enumerate(others)}, t)


def _common_bias(
    frames: Sequence[_Apart],
    node: str,
    guess: float,
    sigma: float,
    tolerance: int,
    floor: float,
    share: float,
    marked: frozenset[str] = frozenset(),
) -> float | None:
    """The common bias of a node over ``frames`` when, in most of them, one bias on all its links explains
    them better than non-line-of-sight on some of them does; else None.

    The node is placed robustly in every frame (positions free per frame), once with one common bias ``b``
    (the window's, refined from ``guess``) and once without. Each frame's links are standardised by
    ``sqrt(sigma^2 + floor^2)`` (``floor``: the links' static error, e.g. multipath on real links), and
    the two explanations of the frame are compared by their squared standardised residuals, each link taken
    as NLOS (which only lengthens ranges: reading long beyond 2) costing 2 instead, and one of them reading
    short instead (against a neighbour whose position its own NLOS links bent away, :func:`_frame_costs`):

    - no node bias, and NLOS on up to :data:`NLOS_LINK_SHARE` of the frame's links (at least
      ``tolerance``; where ``b`` is a bias NLOS gives a blocked robot, :data:`BLOCKED_LINK_SHARE` of them
      leaving :data:`BLOCKED_CLEAR_LINKS`);
    - the common bias, and NLOS on at most ``tolerance`` links.

    A frame counts for a node fault when the second costs :data:`FRAME_MARGIN` less; the node is faulty
    when at least ``share`` of the frames count. NLOS that comes and goes on a few links, or on many links
    by different amounts (a robot behind an obstacle), or one bias that geometry hides (a node at the edge
    that moves out instead), is then no node fault; judging frame by frame (not by sums over frames) keeps
    errors that persist over frames, as static multipath does, from adding up.
    """
    rows = _window_rows(frames, node, marked)
    if rows is None:
        return None
    measured, anchors, mask, start = rows
    count = mask.sum(0)
    links = count > 0
    m = int(np.count_nonzero(links))
    if not _enough_links(m, -1.0):
        return None
    bias = float(guess)
    for _ in range(3):
        r, _ = _place_frames(measured, anchors, mask, bias, sigma, start)
        bias += float(np.median(np.nanmean(r[:, links], axis=0)))
    if not _enough_links(m, bias):
        return None
    scale = math.sqrt(sigma**2 + floor**2)
    r_b, _ = _place_frames(measured, anchors, mask, bias, sigma, start)
    r_0, _ = _place_frames(measured, anchors, mask, 0.0, sigma, start)
    z_b, z_0 = r_b[:, links] / scale, r_0[:, links] / scale
    present = mask[:, links]
    # (NLOS links, in a frame of few links, only as many as leave the node's position and its bias a link
    # to be judged by)
    count = present.sum(1)
    tolerance_now = np.clip(count - 4, 0, tolerance)
    node_fault = _frame_costs(z_b, present, tolerance_now, short=True)
    # A bias that NLOS on the node's links cannot give (negative, or beyond what a blocked robot reads)
    # needs fewer frames: the ones that count for NLOS are where geometry hides the bias. One it can give
    # may be NLOS on most of a blocked robot's links.
    unlike = bias < 0.0 or bias > BLOCKED_NLOS_M
    most = np.maximum(tolerance_now, np.rint(NLOS_LINK_SHARE * count).astype(int))
    if not unlike:
        blocked = np.minimum(np.rint(BLOCKED_LINK_SHARE * count).astype(int), count - BLOCKED_CLEAR_LINKS)
        most = np.maximum(most, blocked)
    links_only = _frame_costs(z_0, present, most, short=True)
    # ... and the common bias fits in itself: its frames' costs no more than about twice what noise leaves
    # (a bias that only fits less badly than no bias, with the node placed far off, is no explanation).
    fits = node_fault <= 2.0 * count + 4.0
    wins = (node_fault + FRAME_MARGIN < links_only) & fits
    if unlike:
        share = min(share, UNLIKE_NLOS_SHARE)
    return bias if np.mean(wins) >= share else None


UNLIKE_NLOS_SHARE = 0.8
"""Least share of a level candidate's frames that must count for a node fault (:func:`_common_bias`) when
its common bias is one NLOS does not give: negative, or beyond :data:`BLOCKED_NLOS_M`."""


NLOS_LINK_SHARE = 0.3
"""Share of a node's links that the explanation by NLOS alone in :func:`_common_bias` may take as in NLOS
at once (at least its tolerance): a robot in NLOS on a third of its links is common in a big swarm."""

BLOCKED_LINK_SHARE = 0.5
"""Share of a node's links that the explanation by NLOS alone in :func:`_common_bias` may take as in NLOS
at once when the common bias is one NLOS gives a blocked robot (0 to :data:`BLOCKED_NLOS_M`), leaving at
least :data:`BLOCKED_CLEAR_LINKS`: a robot behind an obstacle reads long on most of its links, each by its
own amount (in a swarm of 16, one blocked from the first frame, seven of its thirteen unmarked links in
NLOS, was alarmed on a common bias of +0.23 m with NLOS allowed on four). A bias NLOS cannot give keeps
:data:`NLOS_LINK_SHARE`: NLOS on half the links of a node that geometry lets move explains a -3 m fault
as well."""

BLOCKED_CLEAR_LINKS = 5
"""Fewest links the explanation by NLOS on a blocked robot's links leaves in line of sight: the position's
two coordinates and three to judge it by (with fewer, NLOS on four of seven links explains a +0.3 m fault
on all seven as well as the fault does). In a swarm of 8 it allows no more than :data:`NLOS_LINK_SHARE`."""

FRAME_MARGIN = 2.0
"""By how much (squared standardised residuals) one common bias must explain a frame of a node's links
better than NLOS alone, for the frame to count for a node fault (:func:`_common_bias`)."""


def _enough_links(m: int, bias: float) -> bool:
    """Whether ``m`` links of a level candidate are enough to judge a common ``bias`` on
    (:func:`_common_bias`): 5, or 4 for a negative bias, which makes the node's short links negative, and
    refused, leaving it only its long ones (a node of 4 usable links otherwise has its others in NLOS, and
    one bias on the rest is no better explanation than NLOS on two of them)."""
    return m >= (4 if bias < 0.0 else 5)


def _long_links(
    frames: Sequence[_Apart], node: str, sigma: float, floor: float, marked: frozenset[str] = frozenset()
) -> float:
    """Median over ``frames`` of the number of ``node``'s links reading long beyond 2 noise units (with the
    static error ``floor``) where it is placed robustly with no bias: more than a few in most frames, a robot
    in NLOS on most of its links; a node bent by another's fault reads long on its link to it."""
    rows = _window_rows(frames, node, marked)
    if rows is None:
        return 0.0
    measured, anchors, mask, start = rows
    r, _ = _place_frames(measured, anchors, mask, 0.0, sigma, start)
    z = np.where(mask, r, 0.0) / math.sqrt(sigma**2 + floor**2)
    return float(np.median((z > 2.0).sum(axis=1)))


def _frame_costs(
    z: np.ndarray, present: np.ndarray, most_nlos: int | np.ndarray, short: bool = False
) -> np.ndarray:
    """Per frame (W,): squared standardised residuals of the present links, the ``most_nlos`` (one count,
    or one per frame) reading longest beyond 2 taken as NLOS, each costing 2 (a parameter of its own).

    With ``short``, one of them may instead be the link reading shortest beyond -2: NLOS only lengthens
    ranges, but against a neighbour whose own links are in NLOS, and whose fitted position they bent away,
    a link reads short."""
    z = np.where(present, z, 0.0)
    order = np.sort(np.where(present, z, -np.inf), axis=1)[:, ::-1]  # longest first
    rank = np.arange(order.shape[1])[None, :]
    most = np.reshape(most_nlos, (-1, 1))
    nlos = (rank < most) & np.isfinite(order) & (order > 2.0)
    cost = (z * z).sum(1) - np.where(nlos, order**2 - 2.0, 0.0).sum(1)
    if not short or not np.any(most >= 1):
        return cost
    rows = np.arange(len(z))
    low = np.argmin(np.where(present, z, np.inf), axis=1)
    bent = np.where(present, z, np.inf)[rows, low] < -2.0
    rest = present.copy()
    rest[rows, low] = False
    other = _frame_costs(z, rest, np.maximum(most[:, 0] - 1, 0)) + 2.0
    return np.where(bent, np.minimum(cost, other), cost)


def _outliers(
    measured: np.ndarray, anchors: np.ndarray, starts: Iterable[np.ndarray], bias: float, sigma: float
) -> int:
    """Fewest links farther than :data:`INLIER` noise units from a robust placement of a node with its
    bias fixed at ``bias``, over the placements from ``starts``."""
    fewest = len(measured)
    for origin in starts:
        _, r = _tukey_place(measured, anchors, np.array([*origin, bias]), False, sigma)
        fewest = min(fewest, int(np.count_nonzero(np.abs(r) > INLIER * sigma)))
    return fewest


def _peer_innovations(
    links: _Links, innov: _Innovations, node: str
) -> Iterable[tuple[str, int, float, float]]:
    """``(peer, row, innovation, factor)`` of each of ``node``'s links among the innovations."""
    keys = links.keys
    rows = zip(innov.rows.tolist(), innov.innovation.tolist(), innov.factor.tolist(), strict=True)
    for row, value, factor in rows:
        a, b = keys[row]
        if node in (a, b):
            yield (b if a == node else a), row, value, factor


def _moved(
    links: _Links,
    innov: _Innovations,
    node: str,
    positions: Mapping[str, np.ndarray],
    noise: float,
    others: set[str],
) -> bool:
    """Whether a change of ``node``'s own motion explains its links' innovations (without its links to
    ``others``) better than one step of all of them does, parameters counted: their squared standardised
    residuals about ``u . w`` (``u`` the unit vector from each peer to the node, ``w`` one free
    displacement, two parameters) are below those about their mean (one parameter) by more than
    :data:`MOTION_MARGIN`; and those about their mean spread beyond noise
    (:data:`MOTION_SPREAD_FALSE_ALARM`), or one step explains them whatever else does.

    A robot that starts, stops or turns moves every range by the projection of its displacement on the
    link: at the edge of the swarm, where its peers all lie on one side, nearly the same amount on every
    link, which is what a bias that starts looks like. Inside the swarm the projections differ in sign, and
    only a bias moves every link one way."""
    if node not in positions:
        return False
    here = np.asarray(positions[node], float)
    x, u, scale = [], [], []
    for peer, _, value, factor in _peer_innovations(links, innov, node):
        if peer in others or peer not in positions:
            continue
        d = here - np.asarray(positions[peer], float)
        length = math.hypot(d[0], d[1])
        if length < 1e-6:
            continue
        x.append(value)
        u.append(d / length)
        scale.append(noise * math.sqrt(factor))
    if len(x) < 4:
        return False
    w = 1.0 / np.array(scale)
    xw = np.array(x) * w
    uw = np.array(u) * w[:, None]
    mean = float(xw @ w / (w @ w))
    step_rss = float(np.sum((xw - mean * w) ** 2))
    if step_rss <= rss_threshold(len(x) - 1, MOTION_SPREAD_FALSE_ALARM):
        return False  # one step of all the links, as noise spreads it
    shift, *_ = np.linalg.lstsq(uw, xw, rcond=None)
    motion_rss = float(np.sum((xw - uw @ shift) ** 2))
    return motion_rss + MOTION_MARGIN < step_rss


def _bent(links: _Links, node: str, t: float, noise: float, others: set[str]) -> bool:
    """Whether a node's links' histories over the last :data:`BEND_WINDOW_S` (without its links to
    ``others``) bent at one time rather than jumped: a line of each link's own that changes slope at a time
    common to all of them (a hinge) fits them better, by :data:`BEND_MARGIN` squared noise units, than one
    that jumps at a common time (as many parameters).

    A robot that turns, or bounces off a wall, bends the history of every one of its ranges; a line fitted
    across the bend predicts the next range off by an amount that grows with the time since the turn, on
    every link the same way where the robot's peers all lie on one side, which reads as a shared step. A
    bias that starts is a jump of every range at one time, with the ranges' rates unchanged. With one
    measurement after the change the two fit equally well, and the step stands."""
    rows = links.rows_of(node, others)
    times = links.t[rows] - t
    use = np.isfinite(times) & (times >= -BEND_WINDOW_S)
    # (the links with histories long enough to show either: a link whose history restarted has too few)
    enough = use.sum(axis=1) >= BEND_MIN_HISTORY
    if np.count_nonzero(enough) < 4:
        return False
    times, use, values = times[enough], use[enough], links.v[rows][enough]
    # (absent measurements at time 0 and value 0, and out of every basis function)
    times = np.where(use, times, 0.0)
    values = np.where(use, values, 0.0)
    weight = use.astype(float)
    # the times of change tried: midway between consecutive measurements of any of the links (every split
    # of the measurements a jump can make)
    pooled = np.unique(times[use])
    change = 0.5 * (pooled[1:] + pooled[:-1])  # (K,)
    after = times[None] - change[:, None, None]  # (K, L, P)
    ones = np.broadcast_to(weight, after.shape)
    line = np.broadcast_to(times, after.shape)
    best = []
    for extra in ((after > 0).astype(float), np.maximum(after, 0.0)):  # a jump, a change of slope
        basis = np.stack([ones, line, extra * weight], axis=-1)  # (K, L, P, 3)
        normal = einsum("klpi,klpj->klij", basis, basis)
        normal += 1e-9 * (np.trace(normal, axis1=-2, axis2=-1) + 1.0)[..., None, None] * np.eye(3)
        rhs = einsum("klpi,lp->kli", basis, values)
        coef = solve(normal, rhs[..., None])[..., 0]
        resid = values[None] - einsum("klpi,kli->klp", basis, coef)
        best.append(float((resid * resid).sum(axis=(1, 2)).min()))
    jump, hinge = best
    return hinge + BEND_MARGIN * noise * noise < jump


BEND_WINDOW_S = 1.2
"""How far back :func:`_bent` looks into a node's link histories, seconds."""

BEND_MIN_HISTORY = 6
"""Fewest measurements of a link in :data:`BEND_WINDOW_S` for :func:`_bent` to fit it (it needs 4 such
links)."""

BEND_MARGIN = 2.0
"""By how much (squared noise units, summed over the node's links) a change of slope must fit a node's
link histories better than a jump for :func:`_bent` to take its step for a bend."""


MOTION_MARGIN = 2.0
"""By how much (squared standardised residuals) a change of a node's own motion must explain its links'
innovations better than one step of all of them (:func:`_moved`) for the step not to alarm it alone where
geometry cannot tell its direction: the price of its second parameter."""

MOTION_SPREAD_FALSE_ALARM = 0.01
"""Share of one step of all a node's links that noise spreads beyond the chi-square quantile that
:func:`_moved` asks of a step's links before it weighs a change of motion against it: a step whose links
noise alone spreads is a step of the node, whatever else fits it (at the edge of the swarm, where a
displacement's second parameter fits noise, a true fault would otherwise never alarm)."""


def _step_direction(
    previous: FrameEvidence | None,
    links: _Links,
    innov: _Innovations,
    node: str,
    size: float,
    sigma: float,
) -> int:
    """Whether a node's step of ``size`` takes it to a bias (+1), back to none (-1), or cannot tell (0).

    The node's links after the step (a link that has not stepped yet counts as its prediction plus the
    step) are placed robustly against the others' positions of the previous frame, once with no bias and
    once with the bias ``size``; the explanation whose squared standardised residuals (NLOS on up to 2
    links allowed) are lower by 4 wins. A step that ends a fault the detector never alarmed must not open
    one; where geometry cannot tell (a node at the edge can move instead), the caller decides."""
    if previous is None or node not in previous.positions:
        return 0
    measured, anchors = [], []
    for peer, row, value, _ in _peer_innovations(links, innov, node):
        other = previous.positions.get(peer)
        if other is None:
            continue
        newest = float(links.v[row, -1])
        stepped = abs(value - size) <= 0.5 * abs(size)
        measured.append((newest if stepped else newest - value + size) - previous.offset)
        anchors.append(other)
    if len(measured) < 5:
        return 0
    here = previous.positions[node]
    measured_a, anchors_a = np.array(measured), np.array(anchors)
    mask = np.ones((1, len(measured)), bool)
    costs = []
    for b in (0.0, size):
        r, moved = _place_near(measured_a, anchors_a, here, b, sigma, STEP_REACH_M)
        frame_cost = float(_frame_costs((r / sigma)[None], mask, 2)[0])
        costs.append(frame_cost + float(moved @ moved) / STEP_REACH_M**2)
    if costs[1] + 9.0 < costs[0]:
        return 1
    if costs[0] + 9.0 < costs[1]:
        return -1
    return 0


STEP_REACH_M = 0.15
"""How far a node may move between two frames, metres (the spread of the position prior of
:func:`_place_near`): robots move centimetres per frame, while a bias traded for position moves it by
about the bias."""


def _place_near(
    measured: np.ndarray, anchors: np.ndarray, near: np.ndarray, bias: float, sigma: float, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """One node placed against ``anchors`` (m, 2) with its bias fixed at ``bias`` and a Gaussian prior of
    spread ``reach`` around ``near`` (2,) on its position (least squares, then Tukey's biweight). Returns
    the residuals (m,) and the move from ``near`` (2,)."""
    x = np.array(near, dtype=float)
    scale = TUKEY_C * sigma
    for iteration in range(20):
        d_vec = x - anchors
        d = np.maximum(np.linalg.norm(d_vec, axis=1), 1e-9)
        r = measured - d - bias
        if iteration < 4:
            w = np.ones(len(r))
        else:
            u = r / scale
            w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        jac = d_vec / d[:, None]
        normal = jac.T @ (w[:, None] * jac) / sigma**2 + np.eye(2) / reach**2
        grad = jac.T @ (w * r) / sigma**2 - (x - near) / reach**2
        step = np.linalg.solve(normal, grad)
        x += step
        if np.max(np.abs(step)) < 1e-6 and iteration >= 4:
            break
    d = np.maximum(np.linalg.norm(x - anchors, axis=1), 1e-9)
    return measured - d - bias, x - near


# -------------------------------------------------------------------------------------------- the state


@dataclass(frozen=True)
class _Alarm:
    bias: float
    """Tracked bias, metres."""
    since: float
    """Time of the alarm."""
    step: float
    """The step that alarmed the node, grown to its full size while it settled (a level alarm: the bias it
    was alarmed with), metres."""
    cusum: float = 0.0
    """Release CUSUM."""
    support: float = 0.0
    """Frames that clearly favoured the tracked bias, less those that clearly favoured none
    (:attr:`EvidenceConfig.confirm`): confirmed at ``confirm``, refuted at ``-confirm``."""
    level: bool = False
    """Alarmed by its level (the bias one common bias explained over a window), not by a step."""
    onset: float = 0.0
    """A step alarm's step as the frame that alarmed it saw it, metres (0: a level alarm)."""
    hidden: bool = False
    """A step alarm whose bias geometry hid when it came (:func:`_hidden`), after level tests that leaned
    the other way (:func:`_leaned_back`): the node is held out of the fits but not shown as excluded until
    its placements confirm it (:attr:`EvidenceDetector.held`)."""


@dataclass(frozen=True)
class _Settling:
    """A node whose alarm or release is recent: its tracked bias grows, its step is not tested."""

    change: float
    """Time of the alarm or release."""
    until: float
    """End of the settling time; its link histories then restart after ``change``."""
    blocking: bool = True
    """Whether its steps are left untested meanwhile (False after a step short of the threshold: only its
    histories restart, so that a step inside them fakes no step back)."""
    restart_after: float | None = None
    """When set, its link histories restart after ``change`` at the first frame from this time on (a step
    short of the threshold may be the first part of one that a frame taken in mid-round splits: the next
    frame still sees it whole against the histories from before it)."""
    size: float = 0.0
    """Size of the change, metres, in absolute value: the step, or the bias of the alarm released (an
    alarmed node's own alarm says how far it has grown since)."""


@dataclass(frozen=True)
class _LinkTracks:
    """Per link of the recent fits, the frame times, residuals and projection diagonals of its last frames
    (at most ``H``) as (L, H) arrays, newest last, NaN before its first one (a value: updates build a new
    one). A link whose newest frame is more than :attr:`EvidenceConfig.max_gap_s` old has no track (its row
    is empty)."""

    keys: tuple[tuple[str, str], ...] = ()
    index: Mapping[tuple[str, str], int] = field(default_factory=dict)
    t: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    r: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    p: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    length: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    """(L,) frames in each track (0: none)."""


@dataclass(frozen=True)
class _State:
    """Everything a detector keeps between frames (a value: updates build a new one)."""

    last_t: float | None = None
    links: _Links = field(default_factory=_Links)
    levels: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]] = field(default_factory=dict)
    """Per node: :attr:`_LevelFrame.score` and :attr:`_LevelFrame.info` of its recent frames, oldest first
    (what its windowed level tests sum)."""
    apart: Mapping[str, tuple[_Apart, ...]] = field(default_factory=dict)
    """Per node: the recent frames in which its level was beyond the threshold, oldest first."""
    previous: tuple[FrameEvidence, ...] = ()
    """The last few frames, oldest first (their fits place nodes before a step that reaches a frame)."""
    weak: Mapping[str, _Faint] = field(default_factory=dict)
    """Per node: its last shared step short of the threshold (:attr:`EvidenceConfig.weak_step`)."""
    ends: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    """Per node: time and size of its last step judged the end of a fault never alarmed
    (:func:`_onset_after_all`)."""
    unbiased: Mapping[str, float] = field(default_factory=dict)
    """Per node: the last time an exact refit of it was within noise (:data:`UNBIASED_Z`). A node not seen
    so within :data:`UNBIASED_MEMORY_S` may be biased without a step: from its first frame, or by a fault
    that grew in (a linearised level says too little: the position of a node at the edge takes up most of
    its bias)."""
    biased_run: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    """Per node: the first and the last time of its current run of exact refits beyond noise
    (:data:`UNBIASED_Z`), none further apart than :attr:`EvidenceConfig.level_span_s` (a bias a blocked
    robot could have must have been seen for :data:`BLOCKED_MEMORY_S`, not merely never seen unbiased)."""
    explaining: Mapping[str, float] = field(default_factory=dict)
    """Per node: the last time, within :attr:`EvidenceConfig.level_span_s`, that an exact refit of it read
    beyond :data:`FOLLOW_SHARE` of the level threshold and left no more noise than the pooled noise (its bias
    explains its frame) while no refit of it had yet been within noise (:attr:`unbiased`); the nodes not
    alarmed are :attr:`EvidenceDetector.followed`."""
    marks: Mapping[tuple[str, str], tuple[float, float]] = field(default_factory=dict)
    """Links in NLOS, seen by a step of their own: time and size of the step (:func:`_marked_links`)."""
    cleared: Mapping[tuple[str, str], float] = field(default_factory=dict)
    """Links whose NLOS mark a step back ended, with its time, for :attr:`EvidenceConfig.level_span_s`:
    a level candidate's recent frames still hold their NLOS readings."""
    level_tests: Mapping[str, tuple[tuple[float, int, int, float, float], ...]] = field(default_factory=dict)
    """Per node: its recent level tests, oldest first, ``(time, kind, sign, bias, z)``: kind 0 the linearised
    level, 1 the exact refit; sign that of a level beyond the threshold, 0 within it; bias the test's
    estimate, metres; z its null-scaled statistic, in absolute value."""
    wiped_tests: Mapping[str, tuple[tuple[float, int, int, float, float], ...]] = field(default_factory=dict)
    """Per node: its level tests from before the last restart of every node's levels (an alarm or a
    release: the fits change), for :attr:`EvidenceConfig.level_span_s`. They judge only whether a step ends
    a bias (:func:`_cancels_level`), never an alarm: a node whose fault was never alarmed, whose level tests
    saw it, must still have its end taken for an end when another node's alarm or release has just restarted
    the levels (two faults that start together and end together)."""
    alarms: Mapping[str, _Alarm] = field(default_factory=dict)
    settling: Mapping[str, _Settling] = field(default_factory=dict)
    memory: Mapping[str, tuple[float, float, float]] = field(default_factory=dict)
    """Per node: time, bias and onset step of its last fault (alarmed, or judged outside the detector; the
    step is the bias where none was seen)."""
    innovations: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Recent innovations of fresh measurements, in noise units of their prediction (for the noise)."""
    step_z: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Recent step statistics (for their empirical null)."""
    level_z: Mapping[int, np.ndarray] = field(default_factory=dict)
    """Recent level statistics per window length (for their empirical null)."""
    sigmas: np.ndarray = field(default_factory=lambda: _EMPTY)
    """Recent frames' fit noise (metres)."""
    link_tracks: _LinkTracks = field(default_factory=lambda: _LinkTracks())
    """Per link of the fit: frame times, residuals and projection diagonals of its recent frames."""


_INITIAL = _State()


@dataclass(frozen=True)
class DetectorOutput:
    """The detector's state after a frame."""

    alarmed: tuple[str, ...]
    """Alarmed nodes, in the order they were alarmed."""
    biases: dict[str, float]
    """Tracked range bias of each alarmed node, metres."""
    links: tuple[tuple[str, str], ...]
    """Links whose windowed evidence exceeds the link threshold (not links of alarmed nodes)."""
    scores: dict[str, float]
    """Per node: its strongest null-scaled step or level statistic (z-like; higher is more suspicious)."""
    new: tuple[str, ...] = ()
    """Nodes alarmed in this frame."""
    released: tuple[str, ...] = ()
    """Nodes released in this frame."""


MEMO_SIZE = 64
"""Most results kept in one frame's memo (:attr:`FrameEvidence.memo`); the oldest go first."""


def _remember(memo: dict, key: tuple, value):
    """Store ``value`` under ``key`` in a frame's memo, dropping its oldest entry when it is full."""
    if len(memo) >= MEMO_SIZE:
        del memo[next(iter(memo))]
    memo[key] = value
    return value


class EvidenceDetector:
    """Per-node detector over :class:`FrameEvidence`; one :meth:`update` per frame, time given.

    The state is a value (:class:`_State`), and :meth:`update` is a function of the state and the frame:
    detectors of one process handed the same frame object in the same state (agents that started together
    and saw the same frames) compute it once, through the frame's :attr:`~FrameEvidence.memo`.
    """

    def __init__(self, config: EvidenceConfig | None = None) -> None:
        self.config = config if config is not None else EvidenceConfig()
        self._state = _INITIAL
        self._strongest = 0.0

    def quiet(self) -> bool:
        """Whether nothing is under way that the exact probes of a clean-looking frame feed: no alarm, no
        node settling after its alarm or release, no level candidate (no frames kept apart, no recent level
        test beyond the threshold), and every node's score in the last frame (its strongest null-scaled
        step or level statistic) at most half the level threshold. (A step short of the threshold, and the
        restart of a node's histories after it, leave a frame quiet: the probes feed no step statistic.)
        Not before the detector has judged as many frames as its longest level window holds.

        A skipped probe also leaves its test, within the threshold, out of the node's recent level tests,
        which weigh in where a step may end a fault instead of starting one (:func:`_cancels_level`: a
        node's recent tests of one kind all on the step's other side) and in a level candidate's
        persistence. In
        steady state those tests are of noise and decide nothing; in the first frames, whose fits start
        cold and whose exact tests are many (most frames look anomalous), a few tests left without the
        probes' took a fault's onset for the end of one: hence the warm-up. The scenario replays with the
        gate and without it exclude the same nodes in every frame (``tests/test_quiet_gate.py``)."""
        state = self._state
        if state.last_t is None or state.alarms or state.apart:
            return False
        if len(state.sigmas) < min(self.config.level_windows[-1], SIGMA_FRAMES):
            return False
        if any(s.blocking for s in state.settling.values()):
            return False
        if self._strongest > 0.5 * self.config.level_threshold:
            return False
        span = self.config.level_span_s
        return not any(
            e[2] != 0 and state.last_t - e[0] <= span for tests in state.level_tests.values() for e in tests
        )

    @property
    def alarmed(self) -> tuple[str, ...]:
        """Currently alarmed nodes, in the order they were alarmed (the held ones too: every alarmed node is
        left out of the fits and placed on its own)."""
        return tuple(self._state.alarms)

    @property
    def held(self) -> tuple[str, ...]:
        """Alarmed nodes not to be shown as excluded yet: alarmed on a step whose bias geometry hid
        (:data:`HIDDEN_STEP_SIGMA`) after level tests that leaned the other way (:data:`LEANED_Z`), and
        not confirmed by their placements since. Such a step may as well end a fault that geometry never
        showed as start one (the node's position had absorbed the bias, so the step away from it looks like
        a step to one), and excluding a node whose bias barely bends anyone's position costs more than it
        saves; its placements confirm it within frames once geometry shows the bias, and
        :attr:`EvidenceConfig.confirm_s` releases it otherwise."""
        confirm = self.config.confirm
        return tuple(node for node, a in self._state.alarms.items() if a.hidden and a.support < confirm)

    @property
    def shown(self) -> tuple[str, ...]:
        """Alarmed nodes to be shown as excluded: :attr:`alarmed` less :attr:`held`."""
        held = self.held
        return tuple(node for node in self._state.alarms if node not in held)

    @property
    def followed(self) -> tuple[str, ...]:
        """Nodes whose exact refit the next frame should compute however clean it looks
        (:attr:`agent.estimation.EstimatorConfig.follow`), in id order: those not alarmed with an exact
        refit within :attr:`EvidenceConfig.level_span_s` beyond :data:`FOLLOW_SHARE` of the level threshold
        that left no more noise than the pooled noise, none of whose refits had been within noise before it
        (:attr:`_State.explaining`: a fault present from the first frame).

        Such a fault makes no step, and the fault-free fit spreads it over every link: the frame's noise
        reads high (0.15-0.26 m for a +3 m node at the edge, whose refit leaves 0.06-0.14 m), the frame
        looks clean, and the node is refitted only when probed (two nodes a frame) or when its frame looks
        anomalous; with a z of 4-10 frame by frame, too few of its refits fall within the span to persist.
        Followed, it is refitted every frame."""
        state = self._state
        return tuple(sorted((node for node in state.explaining if node not in state.alarms), key=natural_key))

    def bias(self, node: str) -> float | None:
        """Tracked bias of an alarmed node (metres), None when it is not alarmed."""
        alarm = self._state.alarms.get(node)
        return None if alarm is None else alarm.bias

    def reset(self) -> None:
        """Forget all evidence and alarms."""
        self._state = _INITIAL
        self._strongest = 0.0

    def remember(self, node: str, bias: float, t: float) -> None:
        """Note that ``node`` was judged faulty with ``bias`` at ``t`` outside this detector (e.g. by a
        plain one-frame test), so that the step back at the end of its fault ends it instead of being
        taken for a new one."""
        memory = dict(self._state.memory)
        memory[node] = (float(t), float(bias), float(bias))
        self._state = replace(self._state, memory=memory)

    def update(self, t: float, evidence: FrameEvidence, n_nodes: int | None = None) -> DetectorOutput:
        """Add one frame's evidence at time ``t`` (seconds) and return the state after it.

        Args:
            t: frame time; must not decrease.
            evidence: the frame's evidence (:func:`frame_evidence`, computed with the current alarms
                left out of the fit).
            n_nodes: swarm size for the alarm limit (default: the nodes named in the evidence).

        Raises:
            EstimationError: time went backwards or is not finite.
        """
        state = self._state
        if not math.isfinite(t):
            raise EstimationError(f"EvidenceDetector.update: time must be finite, got {t!r}")
        if state.last_t is not None and t < state.last_t:
            raise EstimationError(f"EvidenceDetector.update: time went back from {state.last_t} to {t}")
        key = ("detector", id(state), float(t), n_nodes, self.config)
        found = evidence.memo.get(key)
        if found is not None and found[0]() is state and (shared := found[1]()) is not None:
            self._state = shared
            self._strongest = max(found[2].scores.values(), default=0.0)
            return found[2]
        new_state, output = _advance(state, float(t), evidence, n_nodes, self.config)
        # (the states by weak reference: a state keeps its last frames' evidence, whose memo would keep the
        # states before it, and every state since the first would stay alive)
        _remember(evidence.memo, key, (weakref.ref(state), weakref.ref(new_state), output))
        self._state = new_state
        self._strongest = max(output.scores.values(), default=0.0)
        return output


# ---------------------------------------------------------------------------------------------- the update


def _advance(
    state: _State, t: float, evidence: FrameEvidence, n_nodes: int | None, cfg: EvidenceConfig
) -> tuple[_State, DetectorOutput]:
    """The detector's next state and output (pure)."""
    depth = cfg.step_history + 8
    if state.last_t is not None and t - state.last_t > cfg.max_gap_s:
        state = replace(state, links=_Links(), levels={}, link_tracks=_LinkTracks(), settling={})
        state = replace(state, alarms={k: replace(a, cusum=0.0) for k, a in state.alarms.items()})
    alarms = dict(state.alarms)
    settling = dict(state.settling)
    memory = {k: v for k, v in state.memory.items() if t - v[0] <= cfg.step_memory_s}
    sigmas = _push(state.sigmas, [evidence.sigma], SIGMA_FRAMES)
    fit_sigma = _median(sigmas)

    # Link histories, and the innovations of the links tested in this frame.
    links, rows, new_rows = state.links.recorded(t, evidence, depth)
    # Settled nodes: their link histories restart after the change.
    for node, s in list(settling.items()):
        if t >= s.until:
            links = links.restarted(links.rows_of(node), s.change)
            del settling[node]
        elif s.restart_after is not None and t >= s.restart_after:
            links = links.restarted(links.rows_of(node), s.change)
            settling[node] = replace(s, restart_after=None)
    noise = _spread(state.innovations, 1.2 * fit_sigma)
    noise = max(noise, 1e-3)
    cutoff = np.full(len(rows), t - cfg.step_lag_s)
    frozen = {node: s for node, s in settling.items() if t < s.until and s.blocking}
    if frozen:
        keys = links.keys
        for i, row in enumerate(rows.tolist()):
            for node in keys[row]:
                s = frozen.get(node)
                if s is not None and node in alarms:
                    cutoff[i] = min(cutoff[i], s.change - cfg.step_lag_s)
    innov = _innovations(links, rows, cutoff, t, cfg, noise)
    degree = Counter(chain.from_iterable(evidence.latest or evidence.ranges))  # each node's links
    steps = _node_steps(links, innov, degree, noise, cfg)
    fresh = np.zeros(len(links.keys), bool)  # the link rows with a new measurement
    fresh[rows[new_rows]] = True
    pool = (innov.innovation / np.sqrt(innov.factor))[fresh[innov.rows]]
    innovations = _push(state.innovations, pool, cfg.null_samples)
    step_null = _null_scale(state.step_z)
    step_z = _push(
        state.step_z,
        [s.z for node, s in steps.items() if node not in alarms and node not in frozen],
        cfg.null_samples,
    )

    marks = _marked_links(state.marks, links, innov, steps, noise, t, cfg)
    cleared = {
        **{key: c for key, c in state.cleared.items() if t - c <= cfg.level_span_s and key not in marks},
        **{
            key: t
            for key, mark in state.marks.items()
            if key not in marks and t - mark[0] <= cfg.nlos_memory_s
        },
    }

    def step_of(node: str, onset: bool = True) -> tuple[float, float] | None:
        """Null-scaled z and size of a node's shared step, None without one (a step back that releases
        an alarmed node need not be as uniform as one that alarms it: NLOS may come and go meanwhile)."""
        s = steps.get(node)
        if s is None or not _shared(s, cfg, onset):
            return None
        return s.z / step_null, s.size

    # Release: a step back shared by the node's links, or a CUSUM of "bias 0" against the tracked bias.
    released: list[str] = []
    stepped_back: set[str] = set()
    # Nodes whose link histories restart after this frame (a step back, an end, a step short of the
    # threshold): the step must not stay inside them, where a line fitted across it fakes one the other way.
    restart: set[str] = set()
    for node, alarm in list(alarms.items()):
        step = step_of(node, onset=False)
        if node in frozen:
            # (its step against the histories from before the alarm: the bias it has now; a step of the
            # other sign beyond twice the bias is a fault that changed sign, or a real one after a step
            # alarmed on a bend, not an end)
            grown = step is not None and abs(step[1]) > abs(alarm.bias) and step[1] * alarm.bias > 0
            if grown or (step is not None and abs(step[1]) > FLIP_SHARE * abs(alarm.bias)):
                alarms[node] = alarm = replace(alarm, bias=step[1], step=step[1])
            if _grew(alarm, evidence.alarmed.get(node), cfg):
                released.append(node)
            continue
        # A step back cancels the fault when it takes back half of the tracked bias, or half of the step that
        # started it: where geometry is weak the tracked bias can grow past the fault (a 1 m step tracked
        # at 2.8 m on a node of a swarm of 6), and its end must still end it.
        onset = min(abs(alarm.bias), abs(alarm.step))
        # (the null-scaled z of a step back that takes back half of that, 0 without one)
        back = 0.0
        if step is not None and abs(step[1]) > 0.5 * onset:
            back = -step[0] * math.copysign(1.0, alarm.bias)
        if back > cfg.weak_step:
            released.append(node)
            stepped_back.add(node)
            continue
        ev = evidence.alarmed.get(node)
        if ev is None:  # the node could not be placed: geometry says nothing either way
            continue
        # the frame's release LLR is in units of its own noise estimate; the pooled one is steadier
        llr = ev.release_llr * (evidence.sigma / fit_sigma) ** 2
        if back > BACKED_STEP_Z and ev.information >= cfg.min_release_information and llr > BACKED_LLR:
            # a step back short of the threshold that the frame's placements back (a fast robot's line
            # predictions spread its links' innovations, and a small fault's end falls short of it)
            released.append(node)
            stepped_back.add(node)
            continue
        cap = cfg.release_step_cap
        support = alarm.support
        if support < cfg.confirm:  # once confirmed, confirmed for good
            # frames that clearly favour the tracked bias (or none) count, one each
            refutes = llr > CLEAR_LLR and ev.information >= REFUTE_INFORMATION
            support = min(cfg.confirm, support + (llr < -CLEAR_LLR) - refutes)
        if support < cfg.confirm and (t - alarm.since > cfg.confirm_s or support <= -cfg.confirm):
            released.append(node)  # a step that geometry never confirmed, or refuted
            continue
        if ev.information < cfg.min_release_information:
            alarms[node] = replace(alarm, support=support)
            continue
        cusum = max(0.0, alarm.cusum + min(llr, cap))
        if cusum > cfg.release:
            released.append(node)
            continue
        bias = alarm.bias
        # The tracked bias follows a bias that grows, and comes back down to one a step overestimated (not
        # below half of it: a node at the edge trades its bias for position, and the release test judges
        # what remains): judged against too large a bias, a fault that persists looks like none. A level
        # alarm's bias is one the window's frames agreed on: it only grows (NLOS that fades must not take
        # it down and hold the node).
        if (
            ev.information >= 1.0
            and ev.bias * bias > 0
            and (abs(ev.bias) > abs(bias) or (not alarm.level and abs(ev.bias) >= 0.5 * abs(bias)))
        ):
            bias += cfg.bias_tracking * (ev.bias - bias)
        alarms[node] = replace(alarm, bias=bias, cusum=cusum, support=support)
    for node in released:
        # A step back ends the fault; a release on the CUSUM keeps the fault in memory, so that its step
        # back, when it comes, ends it instead of opening a new one.
        if node in stepped_back:
            memory.pop(node, None)
        else:
            memory[node] = (t, alarms[node].bias, alarms[node].step)
        del alarms[node]
        restart.add(node)

    # Levels: every fitted node's common bias over its windows.
    windows = cfg.level_windows
    longest = windows[-1]
    trim = cfg.level_trim

    def peers_of(node: str, recent: bool = False) -> frozenset[str]:
        """The other ends of a node's marked links (with ``recent``, also of those cleared within
        :attr:`EvidenceConfig.level_span_s`)."""
        keys = (*marks, *cleared) if recent else marks
        return frozenset(b if a == node else a for a, b in keys if node in (a, b))

    # While a node settles, the snapshot still mixes ranges from before its change (a pair's ranges are
    # kept for a while): the fit is in transition, and levels start again after it.
    past_levels = {} if settling else state.levels
    marked_peers = {node: peers_of(node) for node in evidence.nodes}
    # the nodes with marked links as one batch of their own (the others share the frame's)
    with_marks = [node for node, found in marked_peers.items() if found]
    marked_frames: dict[str, _LevelFrame | None] = {}
    if len(with_marks) > 1:
        level_rows = [
            (ev.peers, ev.residuals, ev.projection) for ev in (evidence.nodes[node] for node in with_marks)
        ]
        done = _level_frames(level_rows, trim, [marked_peers[node] for node in with_marks])
        marked_frames = dict(zip(with_marks, done, strict=True))
    levels: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {}
    for node, ev in evidence.nodes.items():
        frame = marked_frames.get(node)
        if frame is None:
            frame = _level_frame(ev, trim, marked_peers[node])
        if longest > 1:
            scores, infos = past_levels.get(node, ((), ()))
            keep = -(longest - 1)
            levels[node] = ((*scores[keep:], frame.score), (*infos[keep:], frame.info))
        else:
            levels[node] = ((frame.score,), (frame.info,))
    level_null = {w: _null_scale(state.level_z.get(w, _EMPTY)) for w in windows}
    level_values: dict[int, list[float]] = {w: [] for w in windows}
    node_levels: dict[str, _Level] = {}
    for node, (scores, infos) in levels.items():
        best: _Level | None = None
        for w in windows:
            if w > len(scores):
                break
            score, info = _level_sums(scores, infos, w)
            if info <= 1e-9:
                continue
            z = score / (fit_sigma * math.sqrt(info))
            level_values[w].append(z)
            scaled = z / level_null[w]
            if best is None or abs(scaled) > abs(best.z):
                best = _Level(scaled, score / info, w)
        if best is not None:
            node_levels[node] = best
    level_z = {w: _push(state.level_z.get(w, _EMPTY), level_values[w], cfg.null_samples) for w in windows}
    # The frame's exact node-bias tests (refits with the node's own bias: a node at the edge that moved out
    # to hide its bias leaves the linearised level near zero, not the refit).
    exact: dict[str, _Level] = {}
    # the nodes followed (a refit beyond FOLLOW_SHARE of the threshold that leaves no more than the pooled
    # noise, none of the node's refits within noise yet)
    explaining = {node: since for node, since in state.explaining.items() if t - since <= cfg.level_span_s}
    follow_bar = FOLLOW_SHARE * cfg.level_threshold
    for node, (z_exact, bias, left) in evidence.hypotheses.items():
        if node not in evidence.nodes or not math.isfinite(z_exact) or bias == 0.0:
            continue
        # in units of the pooled noise, or of what the alternative leaves where that is well beyond it (a
        # bias that only moves the node to take up part of another link's NLOS explains no frame)
        unit = max(fit_sigma, left / DIRTY_REFIT) if math.isfinite(left) else fit_sigma
        scaled = z_exact * evidence.sigma / unit / level_null[windows[0]]
        exact[node] = _Level(math.copysign(scaled, bias), bias, windows[0])
        if abs(scaled) > follow_bar and left <= fit_sigma and node not in state.unbiased:
            explaining[node] = t
    unbiased = {**state.unbiased, **{node: t for node, lv in exact.items() if abs(lv.z) <= UNBIASED_Z}}
    biased_run = {k: run for k, run in state.biased_run.items() if t - run[1] <= cfg.level_span_s}
    for node, lv in exact.items():
        run = biased_run.pop(node, None)
        if abs(lv.z) > UNBIASED_Z:
            biased_run[node] = (t if run is None else run[0], t)
    # Each node's recent tests of either kind, with the sign of those beyond the threshold (0: within).
    tests: dict[str, tuple[tuple[float, int, int, float, float], ...]] = {}
    for node in set(state.level_tests) | set(node_levels) | set(exact):
        kept = state.level_tests.get(node, ())
        # (oldest first: the tests older than the span are a prefix)
        first = 0
        while first < len(kept) and t - kept[first][0] > cfg.level_span_s:
            first += 1
        kept = kept[first:]
        for kind, found in ((0, node_levels.get(node)), (1, exact.get(node))):
            if found is not None:
                beyond = abs(found.z) > cfg.level_threshold
                kept += (
                    (t, kind, int(math.copysign(1, found.z)) if beyond else 0, found.bias, abs(found.z)),
                )
        if kept:
            tests[node] = kept
    wiped = {
        node: recent
        for node, old in state.wiped_tests.items()
        if (recent := tuple(e for e in old if t - e[0] <= cfg.level_span_s))
    }

    def stepless(node: str) -> bool:
        """Whether a node may be biased without a step: none of its exact refits within noise for
        :data:`UNBIASED_MEMORY_S`."""
        return t - unbiased.get(node, -math.inf) > UNBIASED_MEMORY_S

    def persistent(node: str) -> bool:
        """Whether one kind of a node's recent tests is beyond the threshold, with one sign, in at least
        :attr:`EvidenceConfig.level_share` of them, and in at least
        :attr:`EvidenceConfig.level_persistence`; or, for a node that may be biased without a step (none
        of its exact refits within noise for :data:`UNBIASED_MEMORY_S`), its exact refits' median z beyond
        :data:`EXACT_MEDIAN` of the threshold."""
        for kind in (0, 1):
            signs = [e[2] for e in tests.get(node, ()) if e[1] == kind]
            for sign in (-1, 1):
                hits = signs.count(sign)
                if hits >= cfg.level_persistence and hits >= cfg.level_share * len(signs):
                    return True
        exact_tests = [e for e in tests.get(node, ()) if e[1] == 1]
        if not stepless(node) or len(exact_tests) < cfg.level_persistence:
            return False
        side = max(sum(e[3] > 0 for e in exact_tests), sum(e[3] < 0 for e in exact_tests))
        z_median = float(np.median([e[4] for e in exact_tests]))
        bias_median = float(np.median([e[3] for e in exact_tests]))
        if bias_median >= 0.0 and bias_median <= BLOCKED_NLOS_M:
            # a bias a blocked robot reads: a candidate only once it has lasted longer than a blocked period
            run = biased_run.get(node)
            if run is None or t - run[0] <= BLOCKED_MEMORY_S:
                return False
        if side < cfg.level_share * len(exact_tests):
            return False
        if z_median > EXACT_MEDIAN * cfg.level_threshold:
            return True
        if node not in explaining or len(exact_tests) < 2 * cfg.level_persistence:
            return False
        # refitted every frame (followed), the node's refits show its typical z and their spread
        upper = float(np.percentile([e[4] for e in exact_tests], 75))
        return z_median > FOLLOWED_MEDIAN * cfg.level_threshold and upper > cfg.level_threshold

    # Onsets.
    seen = set(evidence.nodes) | set(evidence.alarmed) | {k for pair in evidence.ranges for k in pair}
    n = n_nodes if n_nodes is not None else len(seen)
    limit = max_alarms(n) if cfg.max_alarms is None else min(cfg.max_alarms, max_alarms(n))
    new: list[str] = []
    candidates = []
    weak = {k: v for k, v in state.weak.items() if t - v.t <= cfg.step_memory_s}
    ends = {k: v for k, v in state.ends.items() if t - v[0] <= cfg.step_memory_s}
    ended: list[str] = []
    deferred: set[str] = set()
    # Steps beyond the threshold that are not one step of all the node's links: judged below without the
    # links to nodes stepping in the same frame, if any (two nodes that step together step their shared
    # link by both steps, and each one's step looks uneven with it).
    tangled: list[tuple[float, str, float]] = []
    for node in steps:
        step = step_of(node)
        if node in alarms or node in released or node in frozen:
            continue
        if step is None:
            raw = steps[node]
            if abs(raw.z / step_null) > cfg.step_threshold:
                tangled.append((abs(raw.z / step_null), node, raw.size))
            continue
        if abs(step[0]) <= cfg.step_threshold:
            # A shared step short of the threshold is remembered: if a fault starts with it unseen, the
            # step back that ends it may cross the threshold, and must end it, not open a new one.
            if abs(step[0]) > cfg.weak_step:
                faint = weak.get(node)
                now = _Faint(t, step[1], step[0], steps[node].factor, _measured(links, innov, node))
                twice = _step_seen_twice(faint, now, cfg)
                if twice is not None:
                    assert faint is not None
                    del weak[node]
                    candidates.append((abs(twice), node, 0.5 * (faint.size + step[1])))
                    continue
                if faint is not None and _cancels(step[1], faint.size, step[1]):
                    del weak[node]  # the step back already: the unseen fault has ended
                    ended.append(node)
                elif faint is None or faint.size * step[1] < 0 or abs(step[1]) > abs(faint.size):
                    weak[node] = now
                    deferred.add(node)  # its histories restart after it, once the next frame has seen it
            continue
        candidates.append((abs(step[0]), node, step[1]))
    uneven = {node for _, node, _ in tangled}
    for _, node, size in [*sorted(candidates, reverse=True), *sorted(tangled, reverse=True)]:
        stepping = (set(new) | set(frozen) | stepped_back | set(ended)) - {node}
        if not stepping and node in uneven:
            continue
        if stepping:
            # Its step without its links to nodes stepping themselves (alarmed in this frame, settling after
            # their alarm, stepping back out of one, or ending one never alarmed): two nodes stepping at
            # once step a third one's links to both of them.
            alone = _steps_without(links, innov, degree, noise, cfg, node, stepping)
            if alone is None or not _shared(alone, cfg) or abs(alone.z / step_null) <= cfg.step_threshold:
                continue
            size = alone.size
        last = memory.get(node)
        if last is not None and (_cancels(size, last[1], last[1]) or _cancels(size, last[2], last[2])):
            # the step back of a fault whose alarm was released already (its tracked bias may have grown
            # past the fault, as a step back that releases it may take back its onset step instead)
            del memory[node]
            ended.append(node)
            continue
        # (the tests before this frame: this frame's already see the step)
        before_now = tuple(e for e in tests.get(node, ()) if e[0] < t)
        faint = weak.get(node)
        if faint is not None and _cancels(size, faint.size, size):
            del weak[node]
            if not _refuted(faint, before_now, cfg):
                ended.append(node)  # the step back of a fault whose start was short of the threshold
                continue
        if _onset_after_all(ends.get(node), size, before_now):
            del ends[node]  # the step back of a fault whose onset was taken for the end of another
            ended.append(node)
            continue
        if _cancels_level((*wiped.get(node, ()), *before_now), size, cfg):
            ended.append(node)  # the end of a fault that grew unseen, or whose level was still persisting
            ends[node] = (t, size)
            continue
        before = _before(state.previous, t - cfg.step_lag_s)
        direction = _step_direction(before, links, innov, node, size, noise)
        if direction < 0:
            ended.append(node)  # back to no bias: a fault ending that was never alarmed
            ends[node] = (t, size)
            continue
        if _bent(links, node, t, noise, stepping) or (
            direction == 0 and _moved(links, innov, node, evidence.positions, noise, stepping)
        ):
            # The node's link histories bent rather than jumped (it turned: a placement near its position
            # of a frame before may still favour a bias, as a fast robot moves farther than it allows), or
            # geometry cannot tell and a change of the node's own motion explains its links' innovations
            # better than one bias does: no fault on the step alone. It is remembered as a fault judged
            # outside the alarms is (its end, if it was a fault, ends it, in steps over two frames as well),
            # and the level tests judge the rest.
            memory[node] = (t, size, size)
            deferred.add(node)
            continue
        if len(alarms) >= limit:
            break
        # a step that geometry cannot see, after levels that leaned the other way, may as well end a
        # fault never shown as start one: held (out of the fits, not shown) until its placements confirm it
        hidden = _hidden((before, evidence), node, size, fit_sigma) and _leaned_back(before_now, size, cfg)
        alarms[node] = _Alarm(size, t, size, onset=size, hidden=hidden)
        memory[node] = (t, size, size)
        new.append(node)
    # A common bias is a node fault only in a frame where no node is in the middle of a step that could
    # have made it: a step's first frames bend the fit of everyone until it is alarmed and settled. They
    # bend another node's common bias by less than the step (one of its links, and the positions the step
    # pulls), so a step less than BEND_SHARE of a candidate's bias leaves it judged (in a swarm of 32
    # nodes some node steps or settles in most frames, often bent by the very bias not yet alarmed).
    half_step = 0.5 * cfg.step_threshold
    stirring: dict[str, float] = {}
    for node, size in (
        *((node, abs(s.size)) for node, s in steps.items() if abs(s.z / step_null) > half_step),
        *((node, abs(steps[node].size) if node in steps else math.inf) for node in ended),
        *((node, s.size) for node, s in settling.items()),
        *((node, abs(state.alarms[node].bias)) for node in released),
        *((k, max(abs(a.bias), abs(a.step))) for k, a in alarms.items() if k in new or k in settling),
    ):
        stirring[node] = max(size, stirring.get(node, 0.0))

    def quiet_for(node: str, bias: float) -> bool:
        """Whether no change in this frame could have made a node's common bias (its own, or another
        node's of more than BEND_SHARE of it)."""
        return node not in stirring and all(size < BEND_SHARE * abs(bias) for size in stirring.values())

    # A node whose level is beyond the threshold keeps its frames, with the others fitted without it; once
    # its tests are persistently beyond the threshold, it is alarmed if one common bias explains its links
    # over those frames (on the newest single measurements, whose noise the innovations measure, not
    # inflated by the fault or by NLOS as the fit's residuals are). The strongest candidate first.
    apart: dict[str, tuple[_Apart, ...]] = {}
    level_alarms: set[str] = set()
    ranked = []
    for node in evidence.nodes:
        if node in alarms or node in frozen:
            continue
        # the exact refit of a node that may be biased without a step counts from the share of the
        # threshold its median is held to
        exact_bar = (EXACT_MEDIAN if stepless(node) else 1.0) * cfg.level_threshold
        bars = ((node_levels.get(node), cfg.level_threshold), (exact.get(node), exact_bar))
        found = [lv for lv, bar in bars if lv is not None and abs(lv.z) > bar]
        best = max(found, key=lambda lv: abs(lv.z), default=None)
        if best is not None:
            ranked.append((abs(best.z), node, best))
    for node, frames in state.apart.items():
        recent = frames and t - frames[-1].evidence_t <= cfg.level_span_s
        if node in evidence.nodes and node not in alarms and recent:
            apart[node] = frames

    def level_args(node: str) -> tuple[int, float]:
        """The NLOS links a level candidate's common bias may leave in disagreement, and its links' static
        error."""
        degree_now = sum(1 for other in evidence.positions if other != node)
        return max(0, min(cfg.level_trim, degree_now - 4)), _static_error(state.link_tracks, fit_sigma, node)

    def bent_by_rival(
        node: str,
        bias: float,
        window: tuple[_Apart, ...],
        marked: frozenset[str],
        tolerance: int,
        static: float,
    ) -> bool:
        """Whether the common bias of ``node`` is one that the strongest other level candidate makes: that
        candidate has more links marked as in NLOS or reading long than a node fault may have (a robot in NLOS
        on most of its links, which bends everyone's positions, and beside which an honest node's refits
        read a bias), and the node's window, placed against the others fitted without the rival as well,
        shows none, with links enough left to tell (``tolerance`` and ``static``: the node's,
        ``level_args``)."""
        rival = next((other for _, other, _ in candidates_in_order if other != node), None)
        if rival is None:
            return False
        theirs = tuple(f for f in apart.get(rival, ()) if t - f.evidence_t <= cfg.level_span_s)
        if len(theirs) < cfg.level_persistence:
            return False
        rival_tolerance, rival_static = level_args(rival)
        in_nlos = peers_of(rival, recent=True)
        if len(in_nlos) + _long_links(theirs, rival, noise, rival_static, in_nlos) <= rival_tolerance:
            return False  # no more links in NLOS than a node fault may have (or another's fault bends)
        alone = tuple(_fit_without(f.evidence, node, f.evidence_t, (rival,)) for f in window)
        shared = marked | {rival}
        rows = _window_rows(alone, node, shared)
        if rows is None or not _enough_links(int(np.count_nonzero(rows[2].any(0))), bias):
            return False  # too few links without it to tell
        return _common_bias(alone, node, bias, noise, tolerance, static, cfg.level_share, shared) is None

    candidates_in_order = sorted(ranked, reverse=True)
    if len(alarms) < limit:
        undecided = False
        for _, node, lv in candidates_in_order:
            if not quiet_for(node, lv.bias):
                undecided = True  # its bias, not judged in this frame, bends the weaker ones' as well
                continue
            kept = apart.get(node, ())[-(longest - 1) :] if longest > 1 else ()
            apart[node] = (*kept, _fit_without(evidence, node, t))
            if len(level_alarms) or len(alarms) >= limit or undecided:
                continue
            # its frames of the recent past only: a fault that grows keeps about one bias over them
            window = tuple(f for f in apart[node] if t - f.evidence_t <= cfg.level_span_s)
            if len(window) < _least_window(lv.bias, cfg) or not persistent(node):
                continue
            tolerance, static = level_args(node)
            marked = peers_of(node, recent=True)
            bias = _common_bias(window, node, lv.bias, noise, tolerance, static, cfg.level_share, marked)
            if bias is not None and abs(bias) <= UNCALIBRATED_NODE_M:
                bias = None  # no step, and no more than an antenna delay left uncalibrated gives
            if bias is not None and bent_by_rival(node, bias, window, marked, tolerance, static):
                bias = None
            if bias is not None:
                alarms[node] = _Alarm(bias, t, bias, support=cfg.confirm, level=True)
                memory[node] = (t, bias, bias)
                new.append(node)
                level_alarms.add(node)
            else:
                # A stronger candidate whose links one bias does not explain leaves the weaker ones
                # undecided: whatever bends its links bends theirs to it as well.
                undecided = True
    for node in new:
        if node not in level_alarms:  # a level alarm makes no step to settle
            settling[node] = _Settling(t, t + cfg.settle_s, size=abs(alarms[node].step))
    restart.update(ended)
    for node in restart:
        links = links.restarted(links.rows_of(node), t)
        # its ranges in the snapshot are still mixed for a while: the levels wait
        settling[node] = _Settling(t, t + cfg.settle_s, blocking=False, size=stirring.get(node, 0.0))
    for node in deferred - restart - set(new):
        pending = settling.get(node)
        if pending is not None and pending.restart_after is not None:
            continue  # the restart already due keeps its time (the step is still in view)
        later = t + 0.75 * cfg.step_lag_s
        size = abs(steps[node].size) if node in steps else 0.0
        settling[node] = _Settling(t, t + cfg.settle_s, blocking=False, restart_after=later, size=size)
    if new or released:
        # The alarmed nodes' ranges were in the others' fits (or now join them): their windows restart.
        levels = {}
        wiped = {**wiped, **{node: (*wiped.get(node, ()), *kept) for node, kept in tests.items()}}
    scores: dict[str, float] = {}
    for node in set(steps) | set(node_levels):
        step = steps.get(node)
        value = abs(step.z / step_null) if step is not None else 0.0
        level = node_levels.get(node)
        scores[node] = max(value, abs(level.z) if level is not None else 0.0)
    for node, alarm in alarms.items():
        scores[node] = max(scores.get(node, 0.0), cfg.step_threshold, abs(alarm.bias) / max(fit_sigma, 1e-3))
    link_tracks, reported = _step_links(state.link_tracks, t, evidence, cfg)
    new_state = _State(
        last_t=t,
        links=links,
        levels=levels,
        apart=apart if levels else {},
        level_tests=tests if levels else {},
        wiped_tests=wiped,
        alarms=alarms,
        settling=settling,
        memory=memory,
        innovations=innovations,
        step_z=step_z,
        level_z=level_z,
        sigmas=sigmas,
        link_tracks=link_tracks,
        previous=(*state.previous[-(PREVIOUS_FRAMES - 1) :], evidence),
        marks=marks,
        cleared=cleared,
        weak=weak,
        ends=ends,
        unbiased=unbiased,
        biased_run=biased_run,
        explaining=explaining,
    )
    output = DetectorOutput(
        alarmed=tuple(alarms),
        biases={k: a.bias for k, a in alarms.items()},
        links=reported,
        scores=scores,
        new=tuple(new),
        released=tuple(released),
    )
    return new_state, output


@dataclass(frozen=True)
class _Faint:
    """A node's shared step short of the threshold, in the frame that saw it (:attr:`_State.weak`)."""

    t: float
    """Frame time, seconds."""
    size: float
    """Step size, metres."""
    z: float
    """Null-scaled z."""
    factor: float
    """Mean variance of its innovations in units of the noise variance (:attr:`_Step.factor`)."""
    measured: frozenset[tuple[tuple[str, str], float]]
    """The measurements its innovations are of: (link, time of the newest measurement)."""


def _measured(links: _Links, innov: _Innovations, node: str) -> frozenset[tuple[tuple[str, str], float]]:
    """The measurements of ``node``'s innovations in a frame (:attr:`_Faint.measured`)."""
    keys, newest = links.keys, links.t[innov.rows, -1].tolist()
    return frozenset(
        (keys[row], at) for row, at in zip(innov.rows.tolist(), newest, strict=True) if node in keys[row]
    )


def _step_seen_twice(faint: _Faint | None, now: _Faint, cfg: EvidenceConfig) -> float | None:
    """The joint z of a node's shared step short of the threshold, ``now``, and its last one ``faint``
    when that was the same step, seen a frame earlier (within :attr:`EvidenceConfig.step_lag_s`, of the
    same sign and to within half of its size); None otherwise, or when the joint z is within
    :data:`SEEN_TWICE_Z`.

    The two frames test the same step against about the same prediction: their innovations share the
    prediction's error, a share ``(factor - 1) / factor`` of their variance. A link not measured again
    since the first frame brings the same innovation to both (a measurement stays fresh for
    :attr:`EvidenceConfig.step_lag_s`, two frame periods): with ``c`` of the ``n1`` and ``n2`` measurements
    shared, the two means correlate by ``s = c / sqrt(n1 n2)`` through them and by the prediction's share
    through the rest, ``rho = s + (1 - s) rho_prediction``, and the joint z is
    ``(z1 + z2) / sqrt(2 (1 + rho))``: no more than either frame's when every measurement is shared (links
    ranged at 2-5 Hz). A 0.3 m step at 7 cm of noise is seen at z 4.2-5.8 in each of its two frames and
    at 5.7-5.8 jointly."""
    if faint is None or now.t - faint.t > cfg.step_lag_s + 1e-9 or faint.size * now.size <= 0.0:
        return None
    if abs(now.size - faint.size) > 0.5 * abs(faint.size):
        return None
    rho = max(0.0, (now.factor - 1.0) / now.factor, (faint.factor - 1.0) / faint.factor)
    if now.measured and faint.measured:
        shared = len(now.measured & faint.measured) / math.sqrt(len(now.measured) * len(faint.measured))
        rho = shared + (1.0 - shared) * rho
    joint = (now.z + faint.z) / math.sqrt(2.0 * (1.0 + rho))
    return joint if abs(joint) > SEEN_TWICE_Z else None


SEEN_TWICE_Z = 5.5
"""Joint z of a step seen in two frames, each short of :attr:`EvidenceConfig.step_threshold`, that alarms
the node (:func:`_step_seen_twice`). Below the threshold itself: under no fault a shared step beyond
:attr:`EvidenceConfig.weak_step` is rare, and twice in a row, of one sign and size, rarer; over the whole
stress matrix the joint test at 5.5 instead of 6 excluded no honest node in any more frames, and found 0.3 m
onsets that each frame sees at z 4.2-5.8 (jointly 5.7-5.8) where geometry hid them from the level tests
(at 5.0 it excluded honest nodes in five more cells: docs/detector-history.md)."""


HIDDEN_STEP_SIGMA = 2.5
"""Observability, in noise units, below which a step's bias counts as hidden (:func:`_hidden`): half of what
the scoring counts as observable (:data:`sim_harness.score.OBSERVABLE_SIGMA`)."""
LEANED_Z = 1.0
"""Least median z of a node's recent level tests of one kind, all on a step's other side, for the step to
be taken as possibly the end of a fault they leaned to (:func:`_leaned_back`)."""


def _hidden(frames: Iterable[FrameEvidence | None], node: str, size: float, sigma: float) -> bool:
    """Whether a common bias ``size`` on a node's links is hidden by geometry in each of ``frames`` that
    fitted it (the frame before its step, and the step's own): the residual it would leave in the fit of
    every position, ``|size| sqrt(1^T P 1)``, is under :data:`HIDDEN_STEP_SIGMA` noise units ``sigma``
    (the node's position, and the others', can take it up). Not hidden where no frame fitted it."""
    infos = [float(f.nodes[node].projection.sum()) for f in frames if f is not None and node in f.nodes]
    if not infos:
        return False
    return abs(size) * math.sqrt(max(0.0, max(infos))) < HIDDEN_STEP_SIGMA * sigma


def _leaned_back(
    tests: Sequence[tuple[float, int, int, float, float]], size: float, cfg: EvidenceConfig
) -> bool:
    """Whether a node's recent level tests (``(time, kind, sign, bias, z)``, :attr:`_State.level_tests`,
    before the step) of one kind, at least :attr:`EvidenceConfig.level_persistence` of them, all stood on
    the other side of a step of ``size`` metres, at a median z of at least :data:`LEANED_Z`, with the step
    taking back their median bias to within half of the step. Short of what ends a fault
    (:func:`_cancels_level`): honest nodes lean as much before a fault's onset, so such a step is still
    alarmed; where geometry hides its bias as well (:func:`_hidden`), the alarm is held."""
    for kind in (0, 1):
        side = _other_side(tests, kind, cfg.level_persistence, size)
        if side is not None and side[1] >= LEANED_Z and _cancels(size, float(np.median(side[0])), size):
            return True
    return False


def _other_side(
    tests: Sequence[tuple[float, int, int, float, float]], kind: int, least: int, size: float
) -> tuple[list[float], float] | None:
    """The biases and median z of a node's level tests of ``kind`` (``(time, kind, sign, bias, z)``), when
    there are at least ``least`` of them, all on the other side of a step of ``size``; else None."""
    found = [e for e in tests if e[1] == kind]
    if len(found) < least or any(e[3] * size >= 0 for e in found):
        return None
    return [e[3] for e in found], float(np.median([e[4] for e in found]))


def _cancels(step: float, earlier: float, of: float) -> bool:
    """Whether ``step`` takes back ``earlier`` (a step, or a bias) to within half of ``of`` (one of the two:
    the one whose size the cancelling is judged against), metres."""
    return abs(step + earlier) <= 0.5 * abs(of)


def _refuted(
    faint: _Faint,
    tests: Sequence[tuple[float, int, int, float, float]],
    cfg: EvidenceConfig,
) -> bool:
    """Whether a node's recent level tests (``(time, kind, sign, bias, z)``, :attr:`_State.level_tests`,
    those after the step ``faint`` of :attr:`_State.weak`) say that the step started no fault: at least
    :attr:`EvidenceConfig.level_persistence` tests of one kind, their median bias short of half of the
    step and farther from it than :data:`REFUTE_Z` of their median standard error, and the median of no
    kind reaching half of the step on its side. An honest node's turn or a link's NLOS steps a node short
    of the threshold; a fault of the opposite sign that starts within :attr:`EvidenceConfig.step_memory_s`
    must not be taken for its end. Where geometry hides the bias (a node at the edge that moved out with
    it), the tests are too uncertain to refute it, and the linearised levels, which its position absorbs,
    are held to the exact refits, which it does not."""
    refuted = False
    for kind in (0, 1):
        found = [e for e in tests if e[1] == kind and e[0] > faint.t]
        if not found:
            continue
        bias = float(np.median([e[3] for e in found]))
        if bias * faint.size > 0.0 and abs(bias) >= 0.5 * abs(faint.size):
            return False
        if len(found) >= cfg.level_persistence:
            error = float(np.median([abs(e[3]) / e[4] if e[4] > 0.0 else math.inf for e in found]))
            refuted = refuted or abs(bias - faint.size) > REFUTE_Z * error
    return refuted


REFUTE_Z = 3.0
"""Standard errors by which a node's recent level tests must stand off a step short of the threshold to
refute it as a fault's start (:func:`_refuted`)."""


def _onset_after_all(
    end: tuple[float, float] | None, size: float, tests: Sequence[tuple[float, int, int, float, float]]
) -> bool:
    """Whether a step of ``size`` ends a fault whose onset, the step ``end`` (time, size), was judged the
    end of another: it cancels that step, and the node's recent linearised level tests (``tests``, as
    :attr:`_State.level_tests` keeps them) have stood at that step's bias since, their median on its side
    and at least half its size. A node back at no bias after a true end shows levels near zero, and its
    fault's recurrence (a step like the end's opposite) then opens a fault."""
    if end is None or not _cancels(size, end[1], size):
        return False
    since = [e[3] for e in tests if e[1] == 0 and e[0] > end[0]]
    if not since:
        return False
    median = float(np.median(since))
    return median * end[1] > 0.0 and abs(median) >= 0.5 * abs(end[1])


DIRTY_REFIT = 1.5
"""Times the pooled noise beyond which the noise that a node's exact refit with its own bias leaves
(:attr:`agent.estimation.Estimate.hypothesis_noise`) sets the unit of that refit's z."""


EXACT_MEDIAN = 0.75
"""A node's recent exact refits (:attr:`FrameEvidence.hypotheses`, at least
:attr:`EvidenceConfig.level_persistence`, their biases on one side in :attr:`EvidenceConfig.level_share` of
them) whose median z is beyond this share of :attr:`EvidenceConfig.level_threshold` make it a level
candidate as well, while none of its exact refits has been within noise for :data:`UNBIASED_MEMORY_S`
(:attr:`_State.unbiased`): a fault present from the first frame, or one that ramps in, makes no step, and
its exact refits straddle the threshold (a +1 m fault: z 5-10 frame by frame, median 6.5, at about its bias
each time). A node seen unbiased more recently must show a fault by a step or by the threshold itself: NLOS
that comes and goes holds exact refits of an honest robot about as high for a while."""

BLOCKED_NLOS_M = 0.5
"""Largest common bias, metres, that NLOS on all of a robot's links at once gives it (a robot behind an
obstacle: 0.2-0.5 m each, with little spread in a narrow gamma model). A positive bias of that size from the
first frame is as likely such a robot as a fault, and :data:`EXACT_MEDIAN` takes it for one only once it
has lasted longer than a blocked period (:data:`BLOCKED_MEMORY_S`): a robot blocked from the first frame at
+0.3 m was excluded 2.7 s."""

BLOCKED_WINDOW = 2
"""Frames a level candidate's window needs for a common bias a blocked robot reads (positive, up to
:data:`BLOCKED_NLOS_M`), in units of :attr:`EvidenceConfig.level_persistence` (:func:`_least_window`)."""

UNCALIBRATED_NODE_M = 0.2
"""Largest common bias, metres, that a module's own antenna delay gives a node's links where the modules
are used as they come, corrected with the nominal delay rather than their own: each unit reads long or
short of the swarm's common offset by its own amount from the first frame and never changes (TIERS test1:
+0.12 to +0.27 m per node; with the firmware simulator's unit-to-unit spread, about 7 cm a node, one of 16
stood 0.14 m short of the others' mean, its exact refits reading -0.13 to -0.18 m at z 6-10). A level alarm
sees no step, so a common bias up to this size alarms no one: a swarm of 16 uncalibrated modules excluded an
honest node in 34 % of its frames over four runs, and 6.9 % at 0.15 m. A step of any size still alarms."""


def _least_window(bias: float, cfg: EvidenceConfig) -> int:
    """Fewest frames of a level candidate's window that one common ``bias`` may alarm it on. A bias a
    blocked robot reads needs :data:`BLOCKED_WINDOW` times :attr:`EvidenceConfig.level_persistence`: over
    the first few frames a robot is a candidate, its blocked links can read alike (at 2-5 Hz, four of seven
    at +0.32 to +0.35 m: it was alarmed on +0.30 m over its first five frames, and excluded 1.5 s)."""
    blocked = 0.0 < bias <= BLOCKED_NLOS_M
    return cfg.level_persistence * (BLOCKED_WINDOW if blocked else 1)


BLOCKED_MEMORY_S = 6.0
"""How long a node's exact refits must have read beyond noise (:data:`UNBIASED_Z`) without a break
(:attr:`_State.biased_run`) for a positive bias of at most :data:`BLOCKED_NLOS_M` to make it a level
candidate by the :data:`EXACT_MEDIAN` rule (s). A robot behind an obstacle is blocked for a few seconds
(1-5 s in the simulators' models) and then seen unbiased again; a node fault stays."""
FLIP_SHARE = 2.0
"""A node alarmed on a step, still settling, whose links step beyond this many times its tracked bias the
other way is alarmed on that bias instead (:func:`_advance`)."""

BEND_SHARE = 0.5
"""A step, an end or a release of one node in a frame keeps another node's common bias from a level alarm
only where it is at least this share of that bias (:func:`_advance`): the fit it bends moves the others by
less than the step."""


FOLLOW_SHARE = 0.5
"""Share of :attr:`EvidenceConfig.level_threshold` beyond which one exact refit of a node has it followed
(:attr:`EvidenceDetector.followed`)."""

FOLLOWED_MEDIAN = 0.6
"""A followed node (:attr:`EvidenceDetector.followed`) with at least twice
:attr:`EvidenceConfig.level_persistence` exact refits within the span, their median beyond this share of
:attr:`EvidenceConfig.level_threshold` and their upper quartile beyond the threshold, is a level candidate
as well. Refitted every frame, a node shows its typical z, not the larger ones of the frames that looked
anomalous, which the :data:`EXACT_MEDIAN` rule was set on (`firmware` +0.6 m from the first frame: a median
of about 5 against 5.25). The upper quartile keeps out the NLOS robot whose refits wander at -1.4 to -2.4 m
(median z 4.5, upper quartile 5.3), which the median alone at 0.6 excluded."""

UNBIASED_Z = 1.0
"""|z| of an exact refit within which a node counts as seen unbiased."""

UNBIASED_MEMORY_S = 5.0
"""How long a node seen unbiased (:data:`UNBIASED_Z`) stays out of the :data:`EXACT_MEDIAN` rule (s): NLOS
episodes last 1-5 s. Remembered for good, a node whose refits had once come within noise (a fault that
ramps in, or one from the first frame that geometry hid for a while) never came under the rule (`firmware`
+1 m at 0.1 m/s: 31 % right on observable frames, 50 % with 5 s); remembered 2.5 s, honest robots in NLOS
were excluded (up to 1.4 % of nominal frames)."""

UNSEEN_LEVEL_RATIO = 0.4
"""A step whose opposite a node's persistent level tests saw (at least
:attr:`EvidenceConfig.level_persistence` of them beyond the threshold) ends that bias when their median is
within this ratio of the step either way (:func:`_cancels_level`)."""

UNSEEN_LEVEL_Z = 2.0
"""Least median null-scaled z of a node's recent linearised levels within the threshold, all on one side,
for :func:`_cancels_level` to take a step that cancels their bias for the end of it."""

UNSEEN_EXACT_Z = 3.0
"""The same for a node's recent exact refits, and for linearised levels whose step cancels the exact refits'
bias instead of their own (a windowed level lags a bias that moves; on a node of little information the
exact refits' z runs larger)."""


def _grew(alarm: _Alarm, ev: AlarmedEvidence | None, cfg: EvidenceConfig) -> bool:
    """Whether a step alarm not yet confirmed is a bend instead: its step, still settling, has grown past
    :data:`STEP_GROWTH` times what the frame that alarmed it saw, and the frame's placements of the node
    read less than half of it. A fault's step is whole within a round (a frame taken in mid-round sees
    part of it: 1.0-1.3 times over 49 step alarms of faults of -1 to +3 m in 9 stress cells); a robot that
    turns at the edge of the swarm, its peers on one side, makes its links' line predictions err more and
    more alike frame after frame (2.4 times in 0.6 s, in a swarm of 16), which geometry does not see."""
    if alarm.onset == 0.0 or alarm.support >= cfg.confirm or ev is None:
        return False
    if abs(alarm.step) <= STEP_GROWTH * abs(alarm.onset):
        return False
    return ev.bias * alarm.bias <= 0.0 or abs(ev.bias) < 0.5 * abs(alarm.bias)


STEP_GROWTH = 1.75
"""How many times its first size a step alarm's step may grow to while it settles before :func:`_grew`
takes it for a bend."""


BACKED_STEP_Z = 2.5
"""Least null-scaled z of a step back, short of :attr:`EvidenceConfig.weak_step`, that releases an alarmed
node in a frame whose release LLR (in units of the pooled noise) is beyond :data:`BACKED_LLR`, the step
taking back half of the fault's onset or tracked bias."""

BACKED_LLR = 4.0
"""The frame's LLR of no bias against the tracked one that backs a step back of :data:`BACKED_STEP_Z`."""


UNSEEN_LEVEL_TESTS = 3
"""Recent level tests beyond the threshold, of the sign opposite to a step, by which
:func:`_cancels_level` takes the step for the end of a fault that was never alarmed."""


def _cancels_level(
    tests: Sequence[tuple[float, int, int, float, float]], size: float, cfg: EvidenceConfig
) -> bool:
    """Whether a step of ``size`` metres ends a bias that a node's recent level tests (``(time, kind, sign,
    bias, z)``, :attr:`_State.level_tests`) saw:

    - at least :data:`UNSEEN_LEVEL_TESTS` of them beyond the threshold with the opposite sign, the step
      cancelling their median bias to within half of it, or :attr:`EvidenceConfig.level_persistence` of
      them whose median is within :data:`UNSEEN_LEVEL_RATIO` of the step either way (a windowed level
      lags a bias that grows);
    - or all of its recent linearised levels within the threshold (at least
      :attr:`EvidenceConfig.level_persistence`) on the opposite side with a median z of at least
      :data:`UNSEEN_LEVEL_Z`, the step cancelling their median bias to within half of it, or, with a
      median z of at least :data:`UNSEEN_EXACT_Z`, that of its recent exact refits (at least
      :data:`UNSEEN_LEVEL_TESTS`, all on that side);
    - or all of its recent exact refits (at least :data:`UNSEEN_LEVEL_TESTS`) on the opposite side with a
      median z of at least :data:`UNSEEN_EXACT_Z`, the step cancelling their median bias.

    A fault that grows slowly, or whose level alarm is still gathering its frames, makes no onset step; its
    end does, and must not open a fault of the opposite sign (the node's fit absorbed the bias, so geometry
    alone takes the step back for one)."""

    def cancels(biases: list[float]) -> bool:
        bias = float(np.median(biases))
        return _cancels(size, bias, bias)

    beyond = [e[3] for e in tests if e[2] != 0 and e[2] * size < 0]
    if len(beyond) >= UNSEEN_LEVEL_TESTS and cancels(beyond):
        return True
    if len(beyond) >= cfg.level_persistence:
        bias = float(np.median(beyond))
        if bias * size < 0 and UNSEEN_LEVEL_RATIO * abs(size) <= abs(bias) <= abs(size) / UNSEEN_LEVEL_RATIO:
            return True

    # or all recent tests of one kind within the threshold, on the other side and beyond noise (a node at
    # the edge that moved out with its bias keeps little information on it, but keeps it steadily; one of
    # little information whose estimates wander by a metre says nothing), the step cancelling their bias
    # (or, for steady linearised levels, that of the exact refits, all on that side as well)
    level = _other_side(tests, 0, cfg.level_persistence, size)
    exact = _other_side(tests, 1, UNSEEN_LEVEL_TESTS, size)
    if level is not None and level[1] >= UNSEEN_LEVEL_Z and cancels(level[0]):
        return True
    if exact is None or not cancels(exact[0]):
        return False
    return exact[1] >= UNSEEN_EXACT_Z or (level is not None and level[1] >= UNSEEN_EXACT_Z)


def _static_error(tracks: _LinkTracks, sigma: float, apart: str) -> float:
    """The links' static error (metres): the robust spread of their mean residuals over their recent frames,
    less what white noise of ``sigma`` leaves in such a mean (0 where links hold no error of their own);
    the links of node ``apart`` (the one judged) left out."""
    counts = tracks.length.tolist()
    long = [
        (row, counts[row]) for row, key in enumerate(tracks.keys) if counts[row] >= 8 and apart not in key
    ]
    means = [sum(tracks.r[row, -count:].tolist()) / count for row, count in long]
    if len(means) < 6:
        return 0.0
    spread = 1.4826 * float(np.median(np.abs(np.array(means))))
    length = min(count for _, count in long)
    return math.sqrt(max(0.0, spread**2 - sigma**2 / length))


def _marked_links(
    marks: Mapping[tuple[str, str], tuple[float, float]],
    links: _Links,
    innov: _Innovations,
    steps: Mapping[str, _Step],
    noise: float,
    t: float,
    cfg: EvidenceConfig,
) -> dict[tuple[str, str], tuple[float, float]]:
    """Links in NLOS, seen link by link: a link that steps up on its own (beyond
    :attr:`EvidenceConfig.link_step` noise units, neither end with a shared step beyond
    :attr:`EvidenceConfig.weak_step`) is marked with its step, until it steps back by about as much, or
    :attr:`EvidenceConfig.nlos_memory_s` has passed. A node fault steps all of a node's links together;
    NLOS comes and goes link by link (a fault's onset short of the onset threshold is still no NLOS on the
    links that step with it)."""
    out = {key: mark for key, mark in marks.items() if t - mark[0] <= cfg.nlos_memory_s}
    shared = {node for node, s in steps.items() if abs(s.z) > cfg.weak_step and _shared(s, cfg)}
    # (only a link whose z is beyond the step either way can change its mark)
    z_all = innov.innovation / (noise * np.sqrt(innov.factor))
    beyond = np.flatnonzero(np.abs(z_all) > cfg.link_step).tolist()
    rows, values, z_beyond = (
        innov.rows[beyond].tolist(),
        innov.innovation[beyond].tolist(),
        z_all[beyond].tolist(),
    )
    for row, value, z in zip(rows, values, z_beyond, strict=True):
        key = links.keys[row]
        if key[0] in shared or key[1] in shared:
            continue
        mark = out.get(key)
        if z > cfg.link_step and mark is None:
            out[key] = (t, value)
        elif mark is not None and z < -cfg.link_step and abs(value + mark[1]) < 0.5 * mark[1]:
            del out[key]
    return out


def _step_links(
    tracks: _LinkTracks, t: float, evidence: FrameEvidence, cfg: EvidenceConfig
) -> tuple[_LinkTracks, tuple[tuple[str, str], ...]]:
    """The link tracks after this frame, and the links whose windowed evidence exceeds the threshold."""
    longest = cfg.link_windows[-1]
    keys, index, length = tracks.keys, tracks.index, tracks.length
    times, resid, info = tracks.t, tracks.r, tracks.p
    if times.shape[1] != longest:  # (tracks of another depth: a detector of another configuration)
        keys, index, length = (), {}, np.zeros(0, int)
        times, resid, info = (np.zeros((0, longest)) for _ in range(3))
    links = evidence.links
    order = tuple(links)
    same = order == keys  # (the usual frame: the links of the last ones, in their order)
    added = [] if same else [key for key in order if key not in index]
    if added:
        index = dict(index)
        for key in added:
            index[key] = len(index)
        keys = keys + tuple(added)
        times, resid, info = (
            np.vstack([a, np.full((len(added), longest), np.nan)]) for a in (times, resid, info)
        )
        length = np.concatenate([length, np.zeros(len(added), int)])
    else:
        times, resid, info = times.copy(), resid.copy(), info.copy()
        length = length.copy()
    # tracks whose newest frame is older than the gap end (a link of this frame starts a new one)
    stale = np.flatnonzero(t - times[:, -1] > cfg.max_gap_s)
    if len(stale):
        for a in (times, resid, info):
            a[stale] = np.nan
        length[stale] = 0
    if not links:
        return _LinkTracks(keys, index, times, resid, info, length), ()
    count = len(links)
    rows = slice(None) if same else np.fromiter(map(index.__getitem__, order), int, count)
    values = np.fromiter(chain.from_iterable(links.values()), float, 2 * count).reshape(count, 2)
    for a, new in ((times, np.full(count, t)), (resid, values[:, 0]), (info, values[:, 1])):
        a[rows, :-1] = a[rows, 1:]
        a[rows, -1] = new
    length[rows] = np.minimum(length[rows] + 1, longest)
    # (a window longer than a track sums a NaN, which exceeds nothing)
    exceeds = _link_llr_exceeds(
        resid[rows], info[rows], cfg.link_windows, 2.0 * evidence.sigma**2, cfg.link_threshold
    )
    reported = tuple(sorted(order[i] for i in np.flatnonzero(exceeds).tolist()))
    return _LinkTracks(keys, index, times, resid, info, length), reported


def _link_llr_exceeds(
    values: np.ndarray, info: np.ndarray, windows: Sequence[int], scale: float, threshold: float
) -> np.ndarray:
    """Per row of ``values`` and ``info`` (L, H), the tracks of L links, newest last (NaN before a track's
    first frame): whether the strongest windowed LLR of a bias on the link, ``(sum r)^2 / max(sum p, 1e-9)
    / scale`` over the ``windows`` (lengths in frames, the sums running from the newest frame back),
    exceeds ``threshold``."""
    hit = np.zeros(len(values), bool)
    if not len(values) or not windows:
        return hit
    r_sums = np.cumsum(values[:, ::-1], axis=1)
    p_sums = np.cumsum(info[:, ::-1], axis=1)
    columns = np.array(windows) - 1
    r = r_sums[:, columns]
    return (r * r / np.maximum(p_sums[:, columns], 1e-9) / scale > threshold).any(axis=1)
