"""Detection beyond one frame: per-node evidence accumulated over time (pure, sans-IO).

One frame cannot always tell a faulty node from an honest one: a node at the edge of the swarm hides most
of a common range bias ``b`` by appearing farther out, and non-line-of-sight (NLOS) on a few of a node's
links looks like a small node fault. Over time the two differ in two ways, and :class:`EvidenceDetector`
uses both.

Steps. A node fault (a broken reply timer, a wrong antenna delay) starts and ends as one step of ``b`` on
*all* links of the node at once, while NLOS comes and goes link by link. Each link's measured range is
predicted from a line fitted to its last :attr:`EvidenceConfig.jump_history` frames, ending
:attr:`EvidenceConfig.jump_lag` frames back (a range averages both directions of a pair, which may fall
into consecutive frames); the median of a node's innovations, in units of its standard error, is the
node's step statistic. Ranges cannot hide a step by geometry, so this sees peripheral faults that no
single frame shows; the median ignores NLOS switching on a minority of the links. A step above
:attr:`EvidenceConfig.jump_threshold` alarms the node; for :attr:`EvidenceConfig.jump_lag` + 1 frames its
links' histories stay frozen so the step, and the tracked bias, grow to the full size; then they restart.
A step of the opposite sign of at least half the tracked bias releases an alarmed node.

Windowed likelihood ratio (optional, :attr:`EvidenceConfig.onset`). Per frame (:func:`frame_evidence`) the
nodes that are not alarmed are fitted by linear least squares, and each node keeps, for its links, the
residuals ``r`` and the block ``P`` of the residual projection ``I - J J^+``. A bias on a set of links with
indicator columns ``C``, shared by the frames of a window (positions free per frame), reduces the residual
sum of squares by ``(sum C^T r)^T (sum C^T P C)^{-1} (sum C^T r)`` to first order. The node statistic
(:func:`node_link_llr`) is ``max_S LLR(node + S) - max_S LLR(S)`` over sets ``S`` of at most ``k`` =
:attr:`EvidenceConfig.link_tolerance` of its links, maximised over the window lengths
:attr:`EvidenceConfig.windows`: "one bias on all links" against "a few biased links". It catches slowly
growing faults that make no step, but NLOS on more than ``k`` links of one node reaches it too, so it is off
by default; its values are reported as scores either way. With it on, a node whose per-frame evidence rate
is ``e`` is alarmed within ``ceil(onset / e)`` frames when that fits in the longest window.

Release. An alarmed node leaves the fit and each frame is placed against the others three times: with a
free bias, with its tracked bias and with bias 0 (position refitted each time). ``(RSS(b_ref) - RSS(0)) /
(2 sigma^2)`` feeds a CUSUM that releases the node above :attr:`EvidenceConfig.release`; frames whose
information on the bias (:attr:`AlarmedEvidence.information`) is below
:attr:`EvidenceConfig.min_release_information` are skipped, since there the node trades bias for position
and only a step back can release it. Onset and release on separate statistics give the hysteresis.

Links apart from nodes: every link of the fit keeps its own windowed likelihood ratio for a link bias,
``(sum r_l)^2 / (2 sigma^2 sum P_ll)``; links above :attr:`EvidenceConfig.link_threshold` are reported.
A node is never alarmed for a step on one or two of its links.

Several faults: up to ``f`` nodes may be alarmed at once, several in one frame when they step together.
The redundancy limit is ``f <= min(floor((N - 1) / 3), N - 5)`` for N nodes (:func:`max_alarms`): the
honest nodes must stay a clear majority (the median of a node's innovations must come from honest links),
and at least 5 of them must remain so that their fit keeps redundant links (``(N - f)(N - f - 1) / 2``
ranges against ``2 (N - f) - 3`` coordinates) and each placed node has at least 4 ranges to them.

A gap longer than :attr:`EvidenceConfig.max_gap_s` between frames (or in a link's or node's history) clears
the accumulated evidence and the release CUSUMs: windows and predictions never span a gap. Alarms are kept.

Limits: a fault that grows slowly (a ramp over seconds) makes no step and is found only by the windowed
likelihood ratio; the end of such a fault is a step down, which alarms the then healthy node until the
release test clears it.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import accumulate, chain
from operator import itemgetter

import numpy as np

from .errors import EstimationError
from .pipeline import check_distances
from .refine import Loss, fit

__all__ = [
    "AlarmedEvidence",
    "DetectorOutput",
    "EvidenceConfig",
    "EvidenceDetector",
    "FrameEvidence",
    "NodeEvidence",
    "frame_evidence",
    "max_alarms",
    "node_link_llr",
    "node_link_llr_batch",
]


UNDO_SPREAD_S = 0.5
"""A step back may spread over frames this long (seconds) and still count as one."""


@dataclass(frozen=True)
class EvidenceConfig:
    """How evidence is accumulated. Log-likelihood ratios (LLR) are in natural units (``z^2 / 2``)."""

    windows: tuple[int, ...] = (1, 2, 4, 8, 16)
    """Window lengths in frames over which a shared bias is tested; the longest bounds the onset latency."""
    onset: float | None = None
    """LLR of a node fault over link faults, in some window, that alarms a node (e.g. 40); None leaves
    onsets to steps alone. Off by default: NLOS on more than ``link_tolerance`` links of one node (4-5 of
    7 links at times in the NLOS scenarios) reaches any useful level within seconds."""
    release: float = 3.0
    """CUSUM level of the LLR of "bias 0" against the tracked bias at which an alarmed node is released."""
    link_tolerance: int = 2
    """``k``: links of a node that may be individually biased (NLOS) without making it a node fault."""
    link_threshold: float = 12.5
    """LLR of a bias on one link, in some window, above which the link is reported."""
    max_gap_s: float = 1.0
    """Evidence older than this before a frame, or across a gap between frames, is discarded (seconds)."""
    max_alarms: int | None = None
    """Most nodes alarmed at once; None allows :func:`max_alarms` of the swarm size."""
    bias_tracking: float = 0.2
    """Weight of a new frame in the tracked bias of an alarmed node while its bias grows (0-1)."""
    jump_threshold: float = 6.0
    """z of a step shared by a node's links (median innovation) that alarms or releases the node."""
    jump_lag: int = 2
    """Frames between the end of a link's range history and the range tested for a step (a step can
    reach a node's links in two consecutive frames)."""
    jump_history: int = 8
    """Frames of a link's range history fitted by a line to predict its range."""
    jump_min_history: int = 4
    """Fewest history frames for a prediction."""
    release_step_cap: float = 1.0
    """Largest contribution of one frame to the release CUSUM."""
    step_memory_s: float = 30.0
    """How long a node's last alarmed step is remembered: a step that cancels it within this time ends a
    fault (whose alarm may have been released early) instead of starting one."""
    min_release_information: float = 0.5
    """Information on an alarmed node's bias (:attr:`AlarmedEvidence.information`) below which a frame's
    release evidence is ignored: where the node can trade its bias for position, only a step back shared
    by its links releases it."""

    def __post_init__(self) -> None:
        windows = tuple(int(w) for w in self.windows)
        if not windows or min(windows) < 1:
            raise EstimationError(f"EvidenceConfig.windows must be positive frame counts, got {self.windows}")
        object.__setattr__(self, "windows", tuple(sorted(set(windows))))
        if self.onset is not None and not (math.isfinite(self.onset) and self.onset > 0):
            raise EstimationError(
                f"EvidenceConfig.onset must be positive and finite or None, got {self.onset!r}"
            )
        for name in ("release", "link_threshold", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise EstimationError(f"EvidenceConfig.{name} must be positive and finite, got {value!r}")
        if self.link_tolerance < 0:
            raise EstimationError(f"EvidenceConfig.link_tolerance must be >= 0, got {self.link_tolerance}")
        if self.jump_lag < 1 or self.jump_min_history < 2 or self.jump_history < self.jump_min_history:
            raise EstimationError(
                "EvidenceConfig: need jump_lag >= 1 and 2 <= jump_min_history <= jump_history, got "
                f"{self.jump_lag}, {self.jump_min_history}, {self.jump_history}"
            )
        if not 0.0 < self.bias_tracking <= 1.0:
            raise EstimationError(f"EvidenceConfig.bias_tracking must be in (0, 1], got {self.bias_tracking}")
        if self.max_alarms is not None and self.max_alarms < 0:
            raise EstimationError(f"EvidenceConfig.max_alarms must be >= 0 or None, got {self.max_alarms}")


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
    memo: dict[tuple, object] = field(default_factory=dict, init=False, compare=False, repr=False)
    """What detectors computed from this frame, for the other detectors handed the same object (agents of
    one process sharing their frame evidence): each entry is keyed by everything it depends on (the
    detector's link histories by value, a node's evidence objects by identity, the frame time and the
    configuration), so a detector in the same state takes the result instead of computing it again.
    At most :data:`MEMO_SIZE` entries."""


def _pair_key(a: str, b: str) -> tuple[str, str]:
    from protocol.logs import natural_key

    return (a, b) if natural_key(a) <= natural_key(b) else (b, a)


def frame_evidence(
    dist: np.ndarray,
    ids: Sequence[str],
    positions: np.ndarray,
    offset: float,
    sigma: float,
    alarmed: Iterable[str] = (),
    bias_start: Mapping[str, float] | None = None,
    estimate_offset: bool = False,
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
    iu, ju = np.triu_indices(n, 1)
    ok = np.isfinite(dist[iu, ju])
    ranges = {_pair_key(ids[a], ids[b]): float(dist[a, b]) for a, b in zip(iu[ok], ju[ok], strict=True)}
    empty = FrameEvidence({}, {}, {}, float(sigma), ranges)
    if len(nodes) < 4:
        return empty
    result = fit(
        dist,
        positions,
        nodes=np.array(nodes),
        loss=Loss.LINEAR,
        offset=None if estimate_offset else float(offset),
        max_iterations=10,
    )
    pairs = result.pairs
    if len(pairs) == 0:
        return empty
    pos = result.positions
    local = {k: i for i, k in enumerate(nodes)}
    diff = pos[pairs[:, 0]] - pos[pairs[:, 1]]
    unit = diff / np.maximum(np.linalg.norm(diff, axis=1), 1e-9)[:, None]
    m = len(pairs)
    jac = np.zeros((m, 2 * len(nodes) + int(estimate_offset)))
    rows = np.arange(m)
    for side, sign in ((0, 1.0), (1, -1.0)):
        cols = np.array([2 * local[int(k)] for k in pairs[:, side]])
        jac[rows, cols] = sign * unit[:, 0]
        jac[rows, cols + 1] = sign * unit[:, 1]
    if estimate_offset:
        jac[:, -1] = 1.0
    u, s, _ = np.linalg.svd(jac, full_matrices=False)
    rank = int(np.sum(s > 1e-8 * max(s[0], 1e-12)))
    basis = u[:, :rank]
    proj = np.eye(m) - basis @ basis.T
    resid = result.residuals
    node_ev: dict[str, NodeEvidence] = {}
    for k in nodes:
        mine = np.nonzero((pairs == k).any(1))[0]
        if len(mine) == 0:
            continue
        peers = tuple(ids[int(a if a != k else b)] for a, b in pairs[mine])
        node_ev[ids[k]] = NodeEvidence(peers, resid[mine].copy(), proj[np.ix_(mine, mine)].copy())
    link_ev = {
        _pair_key(ids[int(a)], ids[int(b)]): (float(resid[q]), float(proj[q, q]))
        for q, (a, b) in enumerate(pairs)
    }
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
    return FrameEvidence(node_ev, link_ev, alarmed_ev, float(sigma), ranges)


def _gauss_newton_place(measured, anchors, x, free_bias):
    """Gauss-Newton over the position (and the bias when ``free_bias``) of one node from each of B starts
    ``x`` = (B, 3) rows (x, y, b), each start stopping on its own.

    Returns ``(cost (B,), x (B, 3), unit (B, m, 2))``: the squared residuals, the solutions and the unit
    vectors from the anchors to each solution.
    """
    x = np.array(x, dtype=float)
    size = 3 if free_bias else 2
    diagonal = np.arange(size)
    moving = np.ones(len(x), bool)
    for _ in range(25):
        d_vec = x[:, None, :2] - anchors[None]
        d = np.maximum(np.sqrt(np.einsum("bmi,bmi->bm", d_vec, d_vec)), 1e-9)
        jac = d_vec / d[..., None]
        if free_bias:
            jac = np.concatenate([jac, np.ones((*d.shape, 1))], axis=-1)
        r = measured[None] - d - x[:, 2:3]
        normal = np.matmul(jac.transpose(0, 2, 1), jac)
        normal[:, diagonal, diagonal] += 1e-12 * (np.trace(normal, axis1=1, axis2=2) + 1.0)[:, None]
        step = np.linalg.solve(normal, np.einsum("bmp,bm->bp", jac, r)[..., None])[..., 0]
        step[~moving] = 0.0
        x[:, :size] += step
        moving &= np.max(np.abs(step), axis=1) >= 1e-6
        if not moving.any():
            break
    d_vec = x[:, None, :2] - anchors[None]
    d = np.maximum(np.sqrt(np.einsum("bmi,bmi->bm", d_vec, d_vec)), 1e-9)
    cost = np.sum((measured[None] - d - x[:, 2:3]) ** 2, axis=1)
    return cost, x, d_vec / d[..., None]


def _place_with_bias(row, pos, nodes, offset, start, bias_ref, sigma) -> AlarmedEvidence | None:
    """Place one node against fixed others with a free bias, and with the bias fixed at 0 and at
    ``bias_ref``; None with fewer than 4 ranges."""
    peers = np.array([k for k in nodes if np.isfinite(row[k])])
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
    # The bias fixed at the tracked value and at 0, each from the start and from the free solution.
    fixed_starts = [[*p, b] for b in (float(bias_ref), 0.0) for p in (start, x[:2])]
    fixed_cost, _, _ = _gauss_newton_place(measured, anchors, fixed_starts, False)
    release = (min(fixed_cost[:2]) - min(fixed_cost[2:])) / (2.0 * sigma**2)
    q, _ = np.linalg.qr(unit)
    ones = np.ones(len(peers))
    info = float(ones @ ones - np.sum((q.T @ ones) ** 2))
    return AlarmedEvidence(float(x[2]), max(info, 0.0), x[:2].copy(), float(release))


# ------------------------------------------------------------------------------------- the statistics


@lru_cache(maxsize=64)
def _subsets(m: int, k: int) -> tuple[np.ndarray, ...]:
    """Index arrays of every subset of ``range(m)`` of size 0..k, one (count, size) array per size."""
    out = []
    for size in range(k + 1):
        combos = list(itertools.combinations(range(m), size))
        out.append(np.array(combos, int).reshape(len(combos), size))
    return tuple(out)


def _quadratic(score: np.ndarray, info: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched ``s^T F^{-1} s`` and ``F^{-1} s`` for score (B, p) and information (B, p, p).

    ``F`` gets a ridge of ``1e-9`` of its mean diagonal. Systems of up to three unknowns (all that the
    node-over-links test forms with its default tolerance) are solved in closed form over the whole batch
    (:func:`_quadratic_parts`).
    """
    p = info.shape[-1]
    if p <= 3:
        value, sol = _quadratic_parts(
            [score[:, i] for i in range(p)], [[info[:, i, j] for j in range(p)] for i in range(p)]
        )
        return value, np.stack(sol, 1)
    ridge = 1e-9 * (np.trace(info, axis1=1, axis2=2) / max(p, 1) + 1e-12)
    f = info + ridge[:, None, None] * np.eye(p)
    sol = np.linalg.solve(f, score[..., None])[..., 0]
    return np.einsum("bp,bp->b", score, sol), sol


def _quadratic_parts(
    s: Sequence[np.ndarray], f: Sequence[Sequence[np.ndarray]]
) -> tuple[np.ndarray, list[np.ndarray]]:
    """:func:`_quadratic` for p <= 3 unknowns given element by element: ``s[i]`` and ``f[i][j]`` are arrays
    over the batch, of one shape (C-contiguous ones keep every step a single pass over memory).

    No (B, p, p) arrays are formed, but every element goes through the floats of the stacked
    computation: the trace summed in order from ``f[0][0]``, the ridge added to the diagonal and
    ``0 * ridge`` to the rest, the adjugate solve (``np.linalg.solve`` of the rows where that is singular)
    and ``s^T x`` as :func:`_dot_parts`.

    Returns:
        ``(value, x)``: ``s^T F^{-1} s`` and the p elements of ``F^{-1} s``.
    """
    p = len(s)
    trace = f[0][0]  # the sign of a zero trace is lost to the ridge's 1e-12 anyway
    for i in range(1, p):
        trace = trace + f[i][i]
    ridge = 1e-9 * (trace / p + 1e-12)
    zero = ridge * 0.0
    g = [[f[i][j] + (ridge if i == j else zero) for j in range(p)] for i in range(p)]
    x = _solve_parts(g, s)
    value = _dot_parts(s, x)
    if not np.isfinite(value).all():  # a non-finite element of x makes the value non-finite
        bad = ~np.isfinite(x[0])
        for v in x[1:]:
            bad |= ~np.isfinite(v)
        if bad.any():
            # x holds fresh arrays of the batch's shape (every operand of the solve had that shape)
            rows = np.stack([np.stack([v[bad] for v in row], -1) for row in g], -2)
            solved = np.linalg.solve(rows, np.stack([v[bad] for v in s], -1)[..., None])[..., 0]
            for i in range(p):
                x[i][bad] = solved[:, i]
            value = _dot_parts(s, x)
    return value, x


def _dot_parts(s: Sequence[np.ndarray], x: Sequence[np.ndarray]) -> np.ndarray:
    """``s^T x`` for p <= 3 elements in the order of NumPy's vectorised dot product of short rows (x86
    ``einsum``): ``s0 x0 + s2 x2`` first, then ``s1 x1``, plus 0 (a zero product counts as +0)."""
    if len(s) == 1:
        value = s[0] * x[0]
    elif len(s) == 2:
        value = s[0] * x[0] + s[1] * x[1]
    else:
        value = s[0] * x[0] + s[2] * x[2] + s[1] * x[1]
    value += 0.0
    return value


def _solve_parts(f: Sequence[Sequence[np.ndarray]], s: Sequence[np.ndarray]) -> list[np.ndarray]:
    """``f^{-1} s`` by the adjugate for p <= 3 unknowns given element by element (non-finite where
    singular)."""
    p = len(s)
    with np.errstate(divide="ignore", invalid="ignore"):
        if p == 1:
            return [s[0] / f[0][0]]
        if p == 2:
            (a, b), (c, d) = f
            det = a * d - b * c
            return [(d * s[0] - b * s[1]) / det, (a * s[1] - c * s[0]) / det]
        (a, b, c), (d, e, g), (h, i, j) = f
        c00, c01, c02 = e * j - g * i, g * h - d * j, d * i - e * h
        c10, c11, c12 = c * i - b * j, a * j - c * h, b * h - a * i
        c20, c21, c22 = b * g - c * e, c * d - a * g, a * e - b * d
        det = a * c00 + b * c01 + c * c02
        return [
            (c00 * s[0] + c10 * s[1] + c20 * s[2]) / det,
            (c01 * s[0] + c11 * s[1] + c21 * s[2]) / det,
            (c02 * s[0] + c12 * s[1] + c22 * s[2]) / det,
        ]


def node_link_llr(
    score: np.ndarray, info: np.ndarray, sigma: float, link_tolerance: int
) -> tuple[float, float, tuple[int, ...]]:
    """Evidence for one bias on all of a node's links over up to ``link_tolerance`` biased links.

    Args:
        score: (m,) summed residuals of the node's links, metres.
        info: (m, m) summed projection block of those links.
        sigma: range noise, metres.
        link_tolerance: ``k``, the most links that may be biased on their own.

    Returns:
        ``(llr, bias, links)``: ``max_S LLR(node + S) - max_S LLR(S)`` over ``|S| <= k`` (natural units),
        the node's bias in the best node-plus-links model (metres), and the best link-only set ``S``
        (indices into the links).
    """
    llr, bias, links = node_link_llr_batch(score[None], info[None], sigma, link_tolerance)
    return float(llr[0]), float(bias[0]), links[0]


def node_link_llr_batch(
    score: np.ndarray, info: np.ndarray, sigma: float, link_tolerance: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, ...]]]:
    """:func:`node_link_llr` for B nodes (or windows) with the same number of links at once.

    Args:
        score: (B, m) summed residuals.
        info: (B, m, m) summed projection blocks.
        sigma: range noise, metres.
        link_tolerance: the most links that may be biased on their own.

    Returns:
        ``(llr (B,), bias (B,), links)`` with ``links`` one index tuple per row.
    """
    llr, bias, sizes, picks = _node_link_llr(score, info, sigma, link_tolerance)
    if not len(sizes):
        return llr, bias, [()] * len(llr)
    subsets = _subsets(score.shape[1], max(0, min(link_tolerance, score.shape[1] - 3)))
    links = [
        tuple(int(i) for i in subsets[size][q]) if size else ()
        for size, q in zip(sizes.tolist(), picks.tolist(), strict=True)
    ]
    return llr, bias, links


_CHUNK = 2048
"""Systems solved per array operation of :func:`_node_link_llr` (rows are taken in chunks of about this
many systems so that the temporaries stay in cache)."""


def _subset_values(
    total: np.ndarray,
    grand: np.ndarray,
    score: np.ndarray,
    col_sums: np.ndarray,
    row_sums: np.ndarray,
    flat_info: np.ndarray,
    subset: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The node-plus-links model's ``s^T F^{-1} s`` and bias, and the link-only model's ``s^T F^{-1} s``
    (None for the empty subset), per row and subset of at most 2 links: (B, count) arrays.

    Args:
        total: (B,) summed score of each row's links; ``grand`` (B,) its summed information.
        score: (B, m) scores; ``col_sums``, ``row_sums`` (B, m) the information's column and row sums.
        flat_info: (B, m * m) the information, each row flattened.
        subset: (count, size) link subsets (:func:`_subsets`).
    """
    b_count, m = score.shape
    count, size = subset.shape
    # One C-contiguous (B, count) array per element of the models' scores and information.
    cols = [subset[:, i] for i in range(size)]
    s_all = [np.repeat(total, count).reshape(b_count, count)]
    s_all += [np.take(score, c, axis=1) for c in cols]
    f_all = [[np.repeat(grand, count).reshape(b_count, count)]]
    f_all[0] += [np.take(col_sums, c, axis=1) for c in cols]
    f_all += [
        [np.take(row_sums, c, axis=1), *(np.take(flat_info, c * m + d, axis=1) for d in cols)] for c in cols
    ]
    value, sol = _quadratic_parts(s_all, f_all)
    links = _quadratic_parts(s_all[1:], [row[1:] for row in f_all[1:]])[0] if size else None
    return value, sol[0], links


def _node_link_llr(
    score: np.ndarray, info: np.ndarray, sigma: float, link_tolerance: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`node_link_llr_batch` with the best link-only set of each row as ``(size, index)`` into
    :func:`_subsets` (size 0: no link beats the empty set); empty size and index arrays when m < 3."""
    b_count, m = score.shape
    k = max(0, min(link_tolerance, m - 3))
    if m < 3:
        return np.zeros(b_count), np.zeros(b_count), np.zeros(0, int), np.zeros(0, int)
    best_links = np.zeros(b_count)
    best_size = np.zeros(b_count, int)
    best_pick = np.zeros(b_count, int)
    best_node = np.full(b_count, -np.inf)
    best_bias = np.zeros(b_count)
    rows = np.arange(b_count)
    # The models' design columns are "all links" and one column per link of the subset: their scores and
    # information are sums and picks of the node's score and information.
    total = score.sum(1)
    grand = info.sum((1, 2))
    col_sums = info.sum(1)  # (B, m): sum over rows, per column
    row_sums = info.sum(2)
    flat_info = info.reshape(b_count, m * m)
    for subset in _subsets(m, k):
        count, size = subset.shape
        if count == 0:
            continue
        if size < 3:
            value, bias = np.empty((b_count, count)), np.empty((b_count, count))
            lv = np.empty((b_count, count)) if size else None
            step = max(1, _CHUNK // count)
            for lo in range(0, b_count, step):
                part = slice(lo, lo + step)
                v, b, lvp = _subset_values(
                    total[part],
                    grand[part],
                    score[part],
                    col_sums[part],
                    row_sums[part],
                    flat_info[part],
                    subset,
                )
                value[part], bias[part] = v, b
                if lv is not None:
                    lv[part] = lvp
        else:
            s_all = np.empty((b_count, count, size + 1))
            s_all[..., 0] = total[:, None]
            f_all = np.empty((b_count, count, size + 1, size + 1))
            f_all[..., 0, 0] = grand[:, None]
            s_all[..., 1:] = score[:, subset]
            f_all[..., 0, 1:] = col_sums[:, subset]
            f_all[..., 1:, 0] = row_sums[:, subset]
            f_all[..., 1:, 1:] = info[:, subset[:, :, None], subset[:, None, :]]
            s_all = s_all.reshape(b_count * count, size + 1)
            f_all = f_all.reshape(b_count * count, size + 1, size + 1)
            value, sol = _quadratic(s_all, f_all)
            value, bias = value.reshape(b_count, count), sol[:, 0].reshape(b_count, count)
        q = np.argmax(value, axis=1)
        better = value[rows, q] > best_node
        best_node = np.where(better, value[rows, q], best_node)
        best_bias = np.where(better, bias[rows, q], best_bias)
        if size:
            if size >= 3:
                lv, _ = _quadratic(s_all[:, 1:], f_all[:, 1:, 1:])
                lv = lv.reshape(b_count, count)
            ql = np.argmax(lv, axis=1)
            top = lv[rows, ql]
            better = top > best_links
            best_links = np.where(better, top, best_links)
            best_size[better] = size
            best_pick[better] = ql[better]
    llr = np.maximum(0.0, best_node - best_links) / (2.0 * sigma**2)
    return llr, best_bias, best_size, best_pick


def _line_innovations(
    t: float,
    past_t: tuple[float, ...],
    past_d: Sequence[tuple[float, ...]],
    values: Sequence[float],
    sigma: float,
) -> tuple[list[float], float]:
    """Measured minus predicted range at ``t`` of L links whose past ranges share the frame times ``past_t``,
    each predicted by a line fitted to its past ranges, and the variance of those innovations.

    Args:
        t: time of the tested ranges, seconds.
        past_t: (C,) times of the past ranges, oldest first.
        past_d: L tuples of C past ranges, metres.
        values: L tested ranges, metres.
        sigma: range noise, metres.

    Returns:
        ``(innovations, variance)``: L innovations (metres) and their common variance (m^2).
    """
    count = len(past_t)
    # Every sum runs in order from the oldest point (Python's sum; np.cumsum, not NumPy's pairwise sum,
    # which rounds differently) and squares use Python's power (not always x * x to the last bit): each
    # link gets the floats of a line fit of its own in plain Python.
    t_mean = sum(past_t) / count
    spread = sum((x - t_mean) ** 2 for x in past_t)
    dt = t - t_mean
    variance = sigma**2 * (1.0 + 1.0 / count + (dt**2 / spread if spread > 0 else 0.0))
    ranges = np.array(past_d, dtype=float)
    d_mean = np.cumsum(ranges, axis=1)[:, -1] / count
    if spread > 0:
        deviation = np.array([x - t_mean for x in past_t])
        slope = np.cumsum(deviation * (ranges - d_mean[:, None]), axis=1)[:, -1] / spread
        predicted = d_mean + slope * dt
    else:
        predicted = d_mean + 0.0 * dt
    return (np.array(values, dtype=float) - predicted).tolist(), variance


# -------------------------------------------------------------------------------------------- detector


class _Track:
    """Immutable per-frame history of one link, oldest first: frame times and up to two values per frame.

    A value (equality and a hash computed once), so that the link histories of a detector can key a frame's
    memo and be shared by the detectors in the same state (:meth:`EvidenceDetector._jumps`).
    """

    __slots__ = ("_hash", "info", "times", "values")

    def __init__(
        self, times: tuple[float, ...] = (), values: tuple[float, ...] = (), info: tuple[float, ...] = ()
    ) -> None:
        self.times = times
        """Frame times, seconds."""
        self.values = values
        """The link's range (range history) or residual (link evidence), metres."""
        self.info = info
        """The link's projection diagonal (link evidence only)."""
        self._hash = hash((times, values, info))

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other: object) -> bool:
        if self is other:
            return True
        if not isinstance(other, _Track) or self._hash != other._hash:
            return False
        return self.times == other.times and self.values == other.values and self.info == other.info


def _link_llr(track: _Track, windows: Sequence[int], scale: float) -> float:
    """The strongest windowed LLR of a bias on one link (``(sum r)^2 / max(sum p, 1e-9) / scale`` over the
    window lengths that fit), its sums run from the newest frame back in plain floats."""
    r_sums = list(accumulate(reversed(track.values)))
    p_sums = list(accumulate(reversed(track.info)))
    llr = 0.0
    for w in windows:
        if w > len(r_sums):
            break
        p_sum = p_sums[w - 1]
        value = r_sums[w - 1] ** 2 / (1e-9 if p_sum < 1e-9 else p_sum) / scale  # max(p_sum, 1e-9)
        if value > llr:
            llr = value
    return llr


_NO_TRACK = _Track()

MEMO_SIZE = 64
"""Most results kept in one frame's memo (:attr:`FrameEvidence.memo`); the oldest go first."""


def _remember(memo: dict, key: tuple, value):
    """Store ``value`` under ``key`` in a frame's memo, dropping its oldest entry when it is full (a frame
    object handed to detectors over and over, when the inputs do not change, must not grow without end);
    returns ``value``."""
    if len(memo) >= MEMO_SIZE:
        del memo[next(iter(memo))]
    memo[key] = value
    return value


@dataclass
class _Alarm:
    bias: float
    """Tracked bias, metres."""
    weight: float
    """Information behind the tracked bias."""
    cusum: float = 0.0
    since: float = 0.0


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
    """Per node: ``sqrt(2 LLR)`` of its strongest window (z-like; higher is more suspicious)."""
    new: tuple[str, ...] = ()
    """Nodes alarmed in this frame."""
    released: tuple[str, ...] = ()
    """Nodes released in this frame."""


@dataclass
class EvidenceDetector:
    """Stateful per-node detector over :class:`FrameEvidence`; one :meth:`update` per frame, time given.

    Detectors handed the same frame objects (the agents of one process, through a shared memo of frame
    evidence) compute each frame's link and node statistics once: what one detector computed is kept in the
    frame's :attr:`~FrameEvidence.memo` under its inputs, and a detector in the same state takes it. Each
    detector still keeps and decides on its own state; a detector whose frames differed computes its own
    until its histories equal the others' again.
    """

    config: EvidenceConfig = field(default_factory=EvidenceConfig)
    """Thresholds and windows."""
    _history: dict[str, deque] = field(default_factory=dict, init=False, repr=False)
    # Link histories: mappings that are replaced, never changed in place (detectors may share one).
    _links: Mapping[tuple[str, str], _Track] = field(default_factory=dict, init=False, repr=False)
    _ranges: Mapping[tuple[str, str], _Track] = field(default_factory=dict, init=False, repr=False)
    _settling: dict[str, int] = field(default_factory=dict, init=False, repr=False)
    _alarms: dict[str, _Alarm] = field(default_factory=dict, init=False, repr=False)
    _steps: dict[str, tuple[float, float]] = field(default_factory=dict, init=False, repr=False)
    _undone: dict[str, tuple[float, float]] = field(default_factory=dict, init=False, repr=False)
    _last_t: float | None = field(default=None, init=False, repr=False)

    @property
    def alarmed(self) -> tuple[str, ...]:
        """Currently alarmed nodes, in the order they were alarmed."""
        return tuple(self._alarms)

    def bias(self, node: str) -> float | None:
        """Tracked bias of an alarmed node (metres), None when it is not alarmed."""
        alarm = self._alarms.get(node)
        return None if alarm is None else alarm.bias

    def reset(self) -> None:
        """Forget all evidence and alarms."""
        self._history.clear()
        self._links = {}
        self._ranges = {}
        self._settling.clear()
        self._alarms.clear()
        self._steps.clear()
        self._undone.clear()
        self._last_t = None

    def update(self, t: float, evidence: FrameEvidence, n_nodes: int | None = None) -> DetectorOutput:
        """Add one frame's evidence at time ``t`` (seconds) and return the state after it.

        Args:
            t: frame time; must not decrease.
            evidence: the frame's evidence (:func:`frame_evidence`, computed with the current alarms
                left out of the fit).
            n_nodes: swarm size for the alarm limit (default: the nodes named in the evidence).

        Raises:
            EstimationError: time went backwards.
        """
        cfg = self.config
        if not math.isfinite(t):
            raise EstimationError(f"EvidenceDetector.update: time must be finite, got {t!r}")
        if self._last_t is not None and t < self._last_t:
            raise EstimationError(f"EvidenceDetector.update: time went back from {self._last_t} to {t}")
        if self._last_t is not None and t - self._last_t > cfg.max_gap_s:
            self._history.clear()
            self._links = {}
            self._ranges = {}
            self._settling.clear()
            for alarm in self._alarms.values():
                alarm.cusum = 0.0
        self._last_t = t
        sigma = evidence.sigma
        longest = max(cfg.windows)

        frozen = {node for node, left in self._settling.items() if left > 0}
        jumps = self._jumps(t, evidence, frozen)
        # Just after a step alarm the node's link histories are frozen at their pre-step values, so the
        # step measured against them grows to the full bias (a range averages both directions, which can
        # fall into two frames); then the histories restart.
        for node in frozen:
            self._settling[node] -= 1
            alarm = self._alarms.get(node)
            if alarm is not None and node in jumps and abs(jumps[node][1]) > abs(alarm.bias):
                alarm.bias = jumps[node][1]
            if self._settling[node] <= 0:
                del self._settling[node]
                self._forget_ranges(node)

        # Release: a step back shared by the node's links, or a CUSUM of "bias 0" against the tracked bias.
        released = []
        for node, alarm in list(self._alarms.items()):
            z_jump, step = (0.0, 0.0) if node in frozen else jumps.get(node, (0.0, 0.0))
            if z_jump * math.copysign(1.0, alarm.bias) < -cfg.jump_threshold and abs(step) > 0.5 * abs(
                alarm.bias
            ):
                self._release(node)
                released.append(node)
                continue
            ev = evidence.alarmed.get(node)
            if node in frozen or ev is None or ev.information < cfg.min_release_information:
                continue
            b_t, info = ev.bias, ev.information
            # One frame's release evidence is capped: a single frame (e.g. a few links in NLOS) must not
            # release a node on its own.
            alarm.cusum = max(0.0, alarm.cusum + min(ev.release_llr, cfg.release_step_cap))
            if alarm.cusum > cfg.release:
                self._release(node)
                released.append(node)
                continue
            if info >= 1.0 and abs(b_t) > abs(alarm.bias) and b_t * alarm.bias > 0:
                alarm.bias += cfg.bias_tracking * (b_t - alarm.bias)
            alarm.weight += info

        # Onset: windowed evidence of every fitted node.
        scores: dict[str, float] = {}
        best: tuple[float, str, float] | None = None
        for node, ev in evidence.nodes.items():
            hist = self._history.setdefault(node, deque(maxlen=longest))
            if hist and t - hist[-1][0] > cfg.max_gap_s:
                hist.clear()
            hist.append((t, ev))
        node_llrs = self._node_llrs({node: self._history[node] for node in evidence.nodes}, evidence)
        for node in evidence.nodes:
            llr, bias = node_llrs[node]
            scores[node] = max(math.sqrt(2.0 * llr), abs(jumps.get(node, (0.0, 0.0))[0]))
            if node in self._alarms:
                continue
            if cfg.onset is not None and llr > cfg.onset and (best is None or llr > best[0]):
                best = (llr, node, bias)
        for node, alarm in self._alarms.items():
            scores[node] = max(scores.get(node, 0.0), cfg.jump_threshold, abs(alarm.bias) / sigma)
        for node in [k for k in self._history if k not in evidence.nodes]:
            if self._history[node] and t - self._history[node][-1][0] > cfg.max_gap_s:
                del self._history[node]
        seen = set(evidence.nodes) | set(evidence.alarmed) | {k for pair in evidence.ranges for k in pair}
        n = n_nodes if n_nodes is not None else len(seen)
        limit = max_alarms(n) if cfg.max_alarms is None else min(cfg.max_alarms, max_alarms(n))
        new: list[str] = []
        # A step shared by most links of a node at once is a node fault starting (NLOS comes link by link).
        stepped = sorted(
            (
                (abs(z), node, step)
                for node, (z, step) in jumps.items()
                if abs(z) > cfg.jump_threshold and node not in self._alarms and node not in released
            ),
            reverse=True,
        )
        for _, node, step in stepped:
            if len(self._alarms) >= limit:
                break
            if self._undoes_recent_step(node, step, t):
                # The step back of a fault whose alarm was already released: the node is healthy again.
                continue
            self._alarm(node, step, t)
            self._settling[node] = self.config.jump_lag + 1
            new.append(node)
        if not new and best is not None and len(self._alarms) < limit and best[1] not in released:
            llr, node, bias = best
            self._alarm(node, bias, t)
            self._forget_ranges(node)
            new.append(node)
        if new:
            # The alarmed nodes' ranges were in the others' fits: their windows restart.
            self._history.clear()

        links = self._update_links(t, evidence)
        return DetectorOutput(
            alarmed=self.alarmed,
            biases={k: a.bias for k, a in self._alarms.items()},
            links=links,
            scores=scores,
            new=tuple(new),
            released=tuple(released),
        )

    def _alarm(self, node: str, bias: float, t: float) -> None:
        self._alarms[node] = _Alarm(bias=bias, weight=0.0, since=t)
        self._steps[node] = (t, bias)

    def remember(self, node: str, bias: float, t: float) -> None:
        """Note that ``node`` was judged faulty with ``bias`` at ``t`` outside this detector (e.g. by a
        plain one-frame test), so that the step back at the end of its fault ends it instead of being
        taken for a new one."""
        self._steps[node] = (t, bias)

    def _undoes_recent_step(self, node: str, step: float, t: float) -> bool:
        """True when ``step`` cancels (sign opposite, at least half the size) the node's last alarmed step
        of the past :attr:`EvidenceConfig.step_memory_s`; that memory is then cleared."""
        undone = self._undone.get(node)
        if undone is not None and t - undone[0] <= UNDO_SPREAD_S and undone[1] * step > 0:
            return True  # the same step back, spread over the next frame (ranges average two directions)
        last = self._steps.get(node)
        if last is None or t - last[0] > self.config.step_memory_s:
            return False
        if step * last[1] < 0 and abs(step) > 0.5 * abs(last[1]):
            del self._steps[node]
            self._undone[node] = (t, step)
            # The link histories hold the fault (and, for a fault that grew slowly, its slope): predicted
            # from them, the ranges after the step back would look like a second step.
            self._forget_ranges(node)
            return True
        return False

    def _release(self, node: str) -> None:
        del self._alarms[node]
        self._history.pop(node, None)
        self._settling.pop(node, None)
        self._forget_ranges(node)

    def _forget_ranges(self, node: str) -> None:
        """Restart the range histories of a node's links (a step inside a history would fake another)."""
        if any(node in key for key in self._ranges):
            self._ranges = {key: track for key, track in self._ranges.items() if node not in key}

    def _jumps(self, t: float, evidence: FrameEvidence, frozen: set[str]) -> dict[str, tuple[float, float]]:
        """Per node: z and size of the median step of its links' ranges against their predictions.

        The result and the new range histories are a function of the histories, ``t``, the frame and
        ``frozen``: detectors given the same frame object with equal histories share them through the
        frame's memo (the histories are values; the memo key holds them)."""
        cfg = self.config
        key = (
            "jumps",
            cfg.jump_history,
            cfg.jump_lag,
            cfg.jump_min_history,
            cfg.max_gap_s,
            t,
            frozenset(frozen),
            tuple(self._ranges.items()),
        )
        found = evidence.memo.get(key)
        if found is None:
            found = _remember(evidence.memo, key, self._step_ranges(t, evidence, frozen))
        self._ranges = found[0]
        return found[1]

    def _step_ranges(
        self, t: float, evidence: FrameEvidence, frozen: set[str]
    ) -> tuple[dict[tuple[str, str], _Track], dict[str, tuple[float, float]]]:
        """The range histories after this frame, and :meth:`_jumps`' result."""
        cfg = self.config
        keep = cfg.jump_history + cfg.jump_lag
        state = dict(self._ranges)
        max_gap, lag, min_history = cfg.max_gap_s, cfg.jump_lag, cfg.jump_min_history
        # Links whose past ranges were taken in the same frames share the time part of their line fits. Their
        # time tuples are shared objects (each new one made once per old one), so links are grouped by the
        # identity of their times first, and the groups merged by value after.
        by_identity: dict[tuple[int, int], tuple[tuple[float, ...], list[int]]] = {}
        extended: dict[int, tuple[float, ...]] = {}
        fitted: list[tuple[tuple[str, str], float, tuple[float, ...]]] = []
        for key, value in evidence.ranges.items():
            track = state.get(key, _NO_TRACK)
            times = track.times
            if times and t - times[-1] > max_gap:
                track = _NO_TRACK
                times = track.times
            held = bool(frozen) and (key[0] in frozen or key[1] in frozen)
            count = len(times) if held else max(0, len(times) + 1 - lag)
            if count >= min_history:
                group = by_identity.get((id(times), count))
                if group is None:
                    group = by_identity[id(times), count] = (times[:count], [])
                group[1].append(len(fitted))
                fitted.append((key, value, track.values[:count]))
            if not held:
                new_times = extended.get(id(times))
                if new_times is None:
                    new_times = extended[id(times)] = (*times, t)[-keep:]
                track = _Track(new_times, (*track.values, value)[-keep:])
            state[key] = track
        groups: dict[tuple[float, ...], list[int]] = {}
        for past_t, members in by_identity.values():
            merged = groups.setdefault(past_t, [])
            if merged:
                merged.extend(members)
                merged.sort()
            else:
                merged.extend(members)
        if not fitted:
            return state, {}
        innovations = [0.0] * len(fitted)
        variances = [0.0] * len(fitted)
        sigma = evidence.sigma
        for past_t, members in groups.items():
            innovation, variance = _line_innovations(
                t, past_t, [fitted[i][2] for i in members], [fitted[i][1] for i in members], sigma
            )
            for i, v in zip(members, innovation, strict=True):
                innovations[i] = v
                variances[i] = variance
        per_node: dict[str, list[int]] = {}
        for i, (key, _, _) in enumerate(fitted):
            for node in key:
                per_node.setdefault(node, []).append(i)
        out = {}
        for node, members in per_node.items():
            if len(members) < 4:
                continue
            scale = 1.2533 * math.sqrt(sum(variances[i] for i in members) / len(members) / len(members))
            step = statistics.median(innovations[i] for i in members)
            out[node] = (step / scale, step)
        return state, out

    def _windows(self, frames: Sequence[NodeEvidence]) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(score, info)`` of a node's evidence, oldest first, summed over each window length that fits."""
        lengths = [w for w in self.config.windows if w <= len(frames)]
        if not lengths:
            return []
        longest = frames[-lengths[-1] :]
        peers = longest[-1].peers
        if all(ev.peers == peers for ev in longest):
            # the same links throughout (the usual case): running sums from the newest frame back
            score = np.cumsum(np.array([ev.residuals for ev in reversed(longest)]), axis=0)
            info = np.cumsum(np.array([ev.projection for ev in reversed(longest)]), axis=0)
            return [(score[w - 1], info[w - 1]) for w in lengths]
        # Links came or went: running sums over the union of the longest window's links, each window
        # then keeping the links it saw.
        names = sorted({p for ev in longest for p in ev.peers})
        index = {p: i for i, p in enumerate(names)}
        m = len(names)
        score = np.zeros((len(longest), m))
        info = np.zeros((len(longest), m, m))
        seen = np.zeros((len(longest), m), bool)
        for f, ev in enumerate(reversed(longest)):
            ix = np.array([index[p] for p in ev.peers], dtype=int)
            score[f, ix] = ev.residuals
            info[f, ix[:, None], ix[None, :]] = ev.projection
            seen[f, ix] = True
        score, info, seen = np.cumsum(score, 0), np.cumsum(info, 0), np.logical_or.accumulate(seen, 0)
        out = []
        for w in lengths:
            keep = np.flatnonzero(seen[w - 1])
            out.append((score[w - 1, keep], info[w - 1][np.ix_(keep, keep)]))
        return out

    def _windows_of(
        self, histories: Iterable[Sequence[NodeEvidence]]
    ) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """:meth:`_windows` of several nodes' histories; those that kept the same links throughout their
        longest window are summed together, one array operation per frame for all of them (the sums of
        each window run from the newest frame back, in the floats of :meth:`_windows`)."""
        histories = list(histories)
        out: list[list[tuple[np.ndarray, np.ndarray]] | None] = [None] * len(histories)
        groups: dict[tuple[int, int], list[int]] = {}
        windows = self.config.windows
        for i, frames in enumerate(histories):
            lengths = [w for w in windows if w <= len(frames)]
            if not lengths:
                out[i] = []
                continue
            longest = frames[-lengths[-1] :]
            peers = longest[-1].peers
            if all(ev.peers == peers for ev in longest):
                groups.setdefault((lengths[-1], len(peers)), []).append(i)
            else:
                out[i] = self._windows(frames)
        for (span, _), members in groups.items():
            lengths = [w for w in windows if w <= span]
            # (frames back from the newest, node, ...) stacks, running sums over the first axis
            residuals = np.array([[histories[i][-1 - f].residuals for i in members] for f in range(span)])
            projections = np.array([[histories[i][-1 - f].projection for i in members] for f in range(span)])
            score, info = residuals[0], projections[0]
            sums = {}
            for f in range(span):
                if f:
                    score, info = score + residuals[f], info + projections[f]
                if f + 1 in lengths:
                    sums[f + 1] = (score, info)
            for g, i in enumerate(members):
                out[i] = [(sums[w][0][g], sums[w][1][g]) for w in lengths]
        return out  # type: ignore[return-value]

    def _node_llrs(
        self, histories: dict[str, deque], evidence: FrameEvidence
    ) -> dict[str, tuple[float, float]]:
        """Per node: the strongest windowed node-over-links LLR of its history, and its bias; the windows of
        all nodes not found in the frame's memo are tested in one batch per link count."""
        memo = evidence.memo
        best: dict[str, tuple[float, float]] = {}
        missing: dict[str, tuple[tuple, tuple[NodeEvidence, ...]]] = {}
        for node, hist in histories.items():
            frames = tuple(map(itemgetter(1), hist))
            # The key names the evidence objects by identity; the memo holds them, so their ids stay theirs.
            key = ("node_llr", self.config.windows, self.config.link_tolerance, tuple(map(id, frames)))
            found = memo.get(key)
            if found is not None:
                best[node] = found[1]
            else:
                missing[node] = (key, frames)
        if not missing:
            return best
        windows = self._windows_of(frames for _, frames in missing.values())
        items = [
            (node, *window)
            for node, node_windows in zip(missing, windows, strict=True)
            for window in node_windows
        ]
        by_size: dict[int, list[int]] = {}
        for i, (_, score, _) in enumerate(items):
            by_size.setdefault(len(score), []).append(i)
        llrs = np.zeros(len(items))
        biases = np.zeros(len(items))
        for members in by_size.values():
            llr, bias, _, _ = _node_link_llr(
                np.array([items[i][1] for i in members]),
                np.array([items[i][2] for i in members]),
                evidence.sigma,
                self.config.link_tolerance,
            )
            llrs[members], biases[members] = llr, bias
        found = {node: (0.0, 0.0) for node in missing}
        for i, (node, _, _) in enumerate(items):  # windows in increasing length: the first maximum wins
            if llrs[i] > found[node][0]:
                found[node] = (float(llrs[i]), float(biases[i]))
        for node, (key, frames) in missing.items():
            _remember(memo, key, (frames, found[node]))
            best[node] = found[node]
        return best

    def _update_links(self, t: float, evidence: FrameEvidence) -> tuple[tuple[str, str], ...]:
        """Add the frame's link evidence to the link histories; the links whose windowed evidence exceeds
        the link threshold. Shared through the frame's memo as :meth:`_jumps`."""
        cfg = self.config
        key = ("links", cfg.windows, cfg.max_gap_s, cfg.link_threshold, t, tuple(self._links.items()))
        found = evidence.memo.get(key)
        if found is None:
            found = _remember(evidence.memo, key, self._step_links(t, evidence))
        self._links = found[0]
        return found[1]

    def _step_links(
        self, t: float, evidence: FrameEvidence
    ) -> tuple[dict[tuple[str, str], _Track], tuple[tuple[str, str], ...]]:
        """The link histories after this frame, and :meth:`_update_links`' result."""
        cfg = self.config
        longest = max(cfg.windows)
        state = dict(self._links)
        max_gap = cfg.max_gap_s
        extended: dict[int, tuple[float, ...]] = {}  # new time tuples, shared as in :meth:`_step_ranges`
        for key, (r, p) in evidence.links.items():
            track = state.get(key, _NO_TRACK)
            times = track.times
            if times and t - times[-1] > max_gap:
                track = _NO_TRACK
                times = track.times
            new_times = extended.get(id(times))
            if new_times is None:
                new_times = extended[id(times)] = (*times, t)[-longest:]
            state[key] = _Track(new_times, (*track.values, r)[-longest:], (*track.info, p)[-longest:])
        scale = 2.0 * evidence.sigma**2
        by_length: dict[int, list[tuple[str, str]]] = {}
        for key in list(state):
            track = state[key]
            if key not in evidence.links:
                if not track.times or t - track.times[-1] > cfg.max_gap_s:
                    del state[key]
                continue
            by_length.setdefault(len(track.values), []).append(key)
        reported = []
        threshold = cfg.link_threshold
        for count, keys in by_length.items():
            lengths = [w for w in cfg.windows if w <= count]
            if not lengths:
                continue
            # Running sums from the newest frame back over all links of this history length at once: the
            # floats of :func:`_link_llr`'s sums; its squares (Python's power) may differ from r * r in the
            # last bit, so a link whose windowed evidence is within 1e-9 of the threshold is decided by it.
            size = len(keys) * count
            values = np.fromiter(chain.from_iterable(state[key].values for key in keys), float, size)
            info = np.fromiter(chain.from_iterable(state[key].info for key in keys), float, size)
            values, info = values.reshape(len(keys), count), info.reshape(len(keys), count)
            r_sum, p_sum = values[:, -1], info[:, -1]
            llr = np.zeros(len(keys))
            for w in range(1, lengths[-1] + 1):
                if w > 1:
                    r_sum, p_sum = r_sum + values[:, -w], p_sum + info[:, -w]
                if w in lengths:
                    llr = np.fmax(llr, r_sum * r_sum / np.where(p_sum < 1e-9, 1e-9, p_sum) / scale)
            near = np.abs(llr - threshold) <= 1e-9 * threshold
            for i in np.flatnonzero((llr > threshold) | near).tolist():
                if not near[i] or _link_llr(state[keys[i]], cfg.windows, scale) > threshold:
                    reported.append(keys[i])
        return state, tuple(sorted(reported))
