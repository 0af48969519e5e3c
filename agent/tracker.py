"""Frame-by-frame estimation over a stream of range measurements (sans-IO).

:class:`FrameEstimator` holds a :class:`~agent.estimation.RangeTable` and the previous frame's solution,
which starts the next frame's fit (robots move a few centimetres per frame, so one or two Gauss-Newton steps
suffice and the relative frame stays put from frame to frame). Time is passed in.

With :attr:`FrameConfig.evidence` set, detection accumulates evidence over frames
(:mod:`agent.estimation.temporal`): each frame is estimated with the alarmed nodes excluded (their ranges
do not bend the others; they are placed with a bias of their own), the frame's evidence is computed
without them, and the detector decides which nodes are alarmed for the next frame. The per-frame
pipeline's own exclusions are then switched off (``max_exclusions=0``), so a node is excluded only on
accumulated evidence; a fault that one frame shows clearly is alarmed by the one-frame window at once.
With :attr:`FrameConfig.repair`, alarmed nodes are not excluded but kept with their ranges corrected by
their tracked bias; they are still reported as ``excluded`` (judged anomalous) with their ``biases``.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from agent.estimation import AUTO, Estimate, EstimationError, EstimatorConfig, RangeTable, estimate
from agent.estimation.pipeline import check_distances
from agent.estimation.refine import upper_pairs
from agent.estimation.temporal import EvidenceConfig, EvidenceDetector, FrameEvidence, frame_evidence
from protocol.logs import FrameRecord, natural_key
from protocol.types import RangeMeasurement, node_heights

MAX_COORDINATE_M = 1e4
"""Previous positions farther than this from the origin are not used to start a frame."""

WARM_START_GRID_M = 1e-4
"""Canonical warm starts are rounded to this grid, metres (:func:`canonical_start`)."""


@dataclass(frozen=True)
class FrameConfig:
    """How measurements become frames."""

    period_s: float = 0.1
    """Time between frames (seconds)."""
    max_age_s: float = 0.5
    """A pair's latest range is used while it is at most this old (seconds)."""
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    """Estimation method and thresholds."""
    evidence: EvidenceConfig | None = None
    """Accumulate detection evidence over frames (None: every frame decides on its own)."""
    strong_false_alarm: float | None = None
    """With ``evidence``: per-frame false-alarm rate of the one-frame test that still excludes a node by
    itself (so a fault that grows slowly, which makes no step, is caught once one frame shows it
    plainly); None leaves every exclusion to the accumulated evidence."""
    repair: bool = False
    """With ``evidence``: keep alarmed nodes in the fit with their ranges corrected by their tracked bias,
    instead of excluding them."""
    quiet_gate: bool = True
    """With ``evidence``: a quiet frame (the detector quiet, :meth:`EvidenceDetector.quiet`) whose
    fault-free fit looks clean skips the exact probes of node biases when they could not reach the level
    threshold (:attr:`~agent.estimation.EstimatorConfig.probe_threshold`). False: probe in every frame. Over
    the stress matrix it changes one cell (`plain` N = 8, -0.6 m from the first frame: onset 22 to 2 frames,
    right on observable frames 78 to 65 %), and the scenario replays exclude the same nodes with it and
    without it."""
    antenna_heights: tuple[tuple[str, float], ...] = ()
    """``(node, metres)``: known antenna heights, for modules that do not all stand at one height (a
    tripod beside ground robots). Every range is projected onto the plane before estimation,
    ``sqrt(r^2 - (h_a - h_b)^2)`` (:class:`~agent.estimation.RangeTable`); unlisted nodes are at 0. Without
    it, a module 1.5 m above the others reads 0.14-0.6 m long on every link and is taken for a faulty node
    (README). Given as a mapping or pairs; kept sorted by node."""

    def __post_init__(self) -> None:
        try:
            heights = node_heights(self.antenna_heights)
        except ValueError as exc:
            raise EstimationError(f"FrameConfig.antenna_heights: {exc}") from None
        ordered = tuple(sorted(heights, key=lambda kv: natural_key(kv[0])))
        object.__setattr__(self, "antenna_heights", ordered)


OFFSET_FRAMES = 100
"""Frames whose offset estimates :class:`OffsetPool` pools (10 s at 10 Hz)."""

OFFSET_MIN_FRAMES = 10
"""Frames an :class:`OffsetPool` estimates the offset in (as ``auto``) before it fixes the pooled one."""

OFFSET_GRID_M = 1e-3
"""The pooled offset is rounded to this grid, metres (agents with the same frames then share the same
configuration, and their frames are computed once in one process)."""


class OffsetPool:
    """The common range offset of an ``auto`` configuration, pooled over frames.

    A frame that estimates its own offset lets it take up part of any one node's bias (about a third of it
    in a swarm of 6, where a node holds a third of the links), which hides the node's fault. The pool keeps
    the median of the frames' offsets over the last :data:`OFFSET_FRAMES` frames and, from
    :data:`OFFSET_MIN_FRAMES` on, fixes each frame's offset at it; a frame with the offset fixed adds the
    trimmed mean of its links' residuals to it (robust to the links of one faulty node). The pooled offset
    follows a slow drift of the antenna delays, not a node whose fault starts. A frame that estimates the
    offset and finds a node biased gives the offset fitted with that node's bias
    (:attr:`~agent.estimation.Estimate.node_offset`), so a fault present from the first frame does not go
    into the pool either.
    """

    def __init__(self) -> None:
        self._values: deque[float] = deque(maxlen=OFFSET_FRAMES)
        self._configs: dict[tuple[int, float], EstimatorConfig] = {}
        self._value: float | None = None

    @property
    def value(self) -> float | None:
        """The pooled offset (metres), None while too few frames estimated one."""
        return self._value

    def _pool(self, value: float) -> None:
        """Add one frame's offset and derive the pooled one (rounded to :data:`OFFSET_GRID_M`)."""
        self._values.append(value)
        if len(self._values) >= OFFSET_MIN_FRAMES:
            self._value = round(statistics.median(self._values) / OFFSET_GRID_M) * OFFSET_GRID_M + 0.0

    def config(self, base: EstimatorConfig) -> EstimatorConfig:
        """``base`` with the pooled offset fixed when ``base`` estimates it and the pool holds one."""
        value = self.value
        if base.range_offset != AUTO or value is None:
            return base
        return _derived(self._configs, (id(base), value), lambda: replace(base, range_offset=value))

    def add(self, result: Estimate, dist: np.ndarray) -> None:
        """Pool a frame's offset: the one fitted with the bias of a node the frame found biased
        (:attr:`Estimate.node_offset`), else the trimmed mean of ``d - |p_i - p_j|`` over the links between
        its placed, non-excluded nodes (its own estimate, or the fixed one plus the mean residual)."""
        if result.node_offset is not None and np.isfinite(result.node_offset):
            self._pool(float(result.node_offset))
            return
        if not np.isfinite(result.offset):
            return
        keep = np.isfinite(result.positions).all(1)
        keep[[result.ids.index(node) for node in result.excluded if node in result.ids]] = False
        nodes = np.flatnonzero(keep)
        if len(nodes) < 4:
            return
        sub = np.asarray(dist, dtype=float)
        if len(nodes) < len(sub):
            sub = sub[np.ix_(nodes, nodes)]
        pos = result.positions[nodes]
        iu, ju = upper_pairs(len(nodes))
        upper = sub[iu, ju]
        measured = np.where(np.isfinite(upper), upper, sub[ju, iu])
        ok = np.isfinite(measured)
        if ok.sum() < 6:
            return
        apart = pos[iu[ok]] - pos[ju[ok]]
        fitted = np.sqrt(np.add.reduce(apart * apart, axis=1))  # (numpy.linalg.norm along the rows)
        self._pool(_trimmed_mean(measured[ok] - fitted))


DERIVED_KEPT = 64
"""Derived estimator configurations a cache of :func:`_derived` holds before it starts again."""


def _derived(cache: dict, key, make: Callable[[], EstimatorConfig]) -> EstimatorConfig:
    """The configuration ``cache`` holds under ``key``, made by ``make`` the first time: the same object
    for the same inputs every frame (a shared estimator's memo key compares it at once)."""
    found = cache.get(key)
    if found is None:
        if len(cache) > DERIVED_KEPT:
            cache.clear()
        found = cache[key] = make()
    return found


def _trimmed_mean(values: np.ndarray, cut: float = 0.2) -> float:
    """The mean of ``values`` with ``cut`` of them off each end (robust to one faulty node's links, nearly
    as efficient as the mean)."""
    values = np.sort(values)
    k = int(cut * len(values))
    return float(values[k : len(values) - k].mean())


def estimate_frame(
    dist: np.ndarray,
    ids: tuple[str, ...],
    config: EstimatorConfig,
    init: np.ndarray | None,
    exclude: tuple[str, ...],
) -> Estimate:
    """:func:`agent.estimation.estimate` with positional arguments: the estimator signature that
    :class:`FrameEstimator` and the agent core call (and that shared memos implement)."""
    return estimate(dist, ids, config, init=init, exclude=exclude)


@dataclass(frozen=True, slots=True)
class EvidenceCall:
    """What the frame evidence of a frame with evidence over frames needs besides the frame's estimate
    (:func:`evidence_arguments`), prepared ahead of the frame."""

    alarmed: tuple[str, ...]
    """Nodes the detector had alarmed (excluded from the estimate, tracked with their bias)."""
    outside: tuple[str, ...]
    """Nodes excluded from outside (the swarm's verdict)."""
    tracked: tuple[float | None, ...]
    """The detector's tracked bias of each alarmed node (None: none yet)."""
    sigma: float | None
    """The configured range noise (None: the estimate's)."""
    estimate_offset: bool
    """The range offset is estimated."""
    latest: tuple[np.ndarray, np.ndarray] | None = None
    """``(ranges, times)`` (N, N): the newest single measurement of each pair at the snapshot
    (:meth:`agent.estimation.RangeTable.latest`), which step detection compares."""


@dataclass(frozen=True, slots=True)
class EstimateCall:
    """The estimator call a frame will make, prepared ahead of it (:meth:`agent.core.AgentCore.prepare`,
    :meth:`FrameEstimator.prepare`): a shell can have it computed elsewhere
    (:meth:`agent.estimate_pool.EstimatePool.prefetch`) while its event loop goes on."""

    dist: np.ndarray
    """(N, N) the frame's range snapshot."""
    ids: tuple[str, ...]
    """The frame's nodes."""
    config: EstimatorConfig
    """The estimator configuration."""
    init: np.ndarray | None
    """(N, 2) the warm start in canonical coordinates, or None."""
    exclude: tuple[str, ...]
    """Nodes excluded from the estimate."""
    evidence: EvidenceCall | None = None
    """With evidence over frames: what the frame's evidence needs besides the estimate."""


def evidence_arguments(
    call: EvidenceCall, dist: np.ndarray, ids: tuple[str, ...], result: Estimate
) -> tuple[tuple, dict] | None:
    """The arguments of :func:`agent.estimation.temporal.frame_evidence` for a frame whose estimate is
    ``result`` (a tuple, then a dict of keywords), or None when the frame has no evidence (fewer than three
    nodes, no noise level)."""
    sigma = call.sigma or result.sigma
    if len(ids) < 3 or not sigma > 0:
        return None
    alarmed = list(dict.fromkeys([*call.alarmed, *call.outside, *result.excluded]))
    bias_start = {
        node: tracked or result.biases.get(node, 0.0)
        for node, tracked in zip(call.alarmed, call.tracked, strict=True)
    }
    positional = (dist, ids, result.positions, result.offset, sigma)
    scores = result.scores.tolist()
    noise = result.hypothesis_noise
    hypotheses = {
        node: (float(scores[ids.index(node)]), bias, noise.get(node, math.nan))
        for node, bias in sorted(result.hypotheses.items())
    }
    keywords = {
        "alarmed": alarmed,
        "bias_start": bias_start,
        "estimate_offset": call.estimate_offset,
        "latest": call.latest,
        "hypotheses": hypotheses,
        "fault_free": result.fault_free,
    }
    return positional, keywords


class WarmStarts:
    """The previous frame's solution, which starts the next frame: :func:`warm_start` from the last
    estimate, taken straight from its positions when the next frame has the same ids in the same order
    (the usual case) and from its placed positions by id otherwise."""

    def __init__(self) -> None:
        self._previous: dict[str, np.ndarray] = {}
        self._last: Estimate | None = None

    def keep(self, result: Estimate) -> None:
        """Remember ``result`` to start the next frame."""
        self._last = result

    def forget(self, node: str) -> None:
        """Start no frame from ``node``'s last position again (it left the swarm)."""
        self._positions().pop(node, None)

    def _positions(self) -> dict[str, np.ndarray]:
        """The placed positions by id (:func:`placed_positions`, derived from the last estimate when first
        needed)."""
        if self._last is not None:
            self._previous = placed_positions(self._last)
            self._last = None
        return self._previous

    def start(self, ids: tuple[str, ...]) -> np.ndarray | None:
        """Start positions (N, 2) for ``ids``, or None (see :func:`warm_start`)."""
        last = self._last
        if last is None or not ids or last.ids != ids:
            return warm_start(self._positions(), ids)
        positions = last.positions
        if not np.isfinite(positions).all():
            return None  # a node was not placed: no warm start
        return None if np.abs(positions).max() > MAX_COORDINATE_M else np.array(positions)


class FrameEstimator:
    """Turns measurements into estimates, one frame at a time.

    Args:
        config: frame parameters.
        estimator: ``(dist, ids, config, init, exclude) -> Estimate``, default
            :func:`agent.estimation.estimate` (agents in one process pass a shared memo).
        evidence: the frame-evidence function, default :func:`agent.estimation.temporal.frame_evidence`
            (likewise).
    """

    def __init__(
        self,
        config: FrameConfig = FrameConfig(),
        *,
        estimator: Callable[..., Estimate] | None = None,
        evidence: Callable[..., FrameEvidence] | None = None,
    ) -> None:
        self.config = config
        self._estimate = estimator if estimator is not None else estimate_frame
        self._evidence = evidence if evidence is not None else frame_evidence
        self.table = RangeTable(heights=dict(config.antenna_heights))
        self._starts = WarmStarts()
        self.detector = EvidenceDetector(config.evidence) if config.evidence is not None else None
        self._derived: tuple[EstimatorConfig, EstimatorConfig, EstimatorConfig] | None = None
        self._following: dict[tuple[bool, tuple[str, ...]], EstimatorConfig] = {}
        """The derived configurations (:meth:`_evidence_estimator_config`) with the nodes the detector
        follows (:attr:`EvidenceDetector.followed`), by quiet frame and nodes; emptied with the derived
        ones."""
        self.offsets = OffsetPool()
        """The pooled common offset (:class:`OffsetPool`) when the estimator's is ``auto``."""

    def add(self, measurements: Iterable[RangeMeasurement]) -> None:
        """Record measurements; unusable ranges are refused and counted by the range table."""
        self.table.extend(measurements)

    def forget(self, node: str) -> None:
        """Drop everything held about ``node`` (it left the swarm): its ranges and its last position."""
        self.table.forget(node)
        self._starts.forget(node)

    def frame(
        self,
        now: float,
        ids: Sequence[str] | None = None,
        exclude: Sequence[str] = (),
        dist: np.ndarray | None = None,
        latest: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Estimate:
        """Estimate the frame ending at ``now`` for ``ids`` (default: every node seen so far).

        ``exclude`` names nodes excluded from outside (e.g. by the swarm's vote), passed to
        :func:`~agent.estimation.estimate` together with the nodes the evidence detector has alarmed.
        ``dist`` is the range table's snapshot for ``ids`` at ``now`` when the caller already took it, and
        ``latest`` its newest measurements (:meth:`~agent.estimation.RangeTable.latest`) likewise (taken
        from the table only with the snapshot; a caller's snapshot without them is judged on itself).
        """
        if ids is None:
            ids = sorted(self.table.nodes, key=natural_key)
        ids = tuple(ids)
        if dist is None:
            dist = self.table.snapshot(now, self.config.max_age_s, ids)
            if self.detector is not None and latest is None:
                latest = self.table.latest(now, self.config.max_age_s, ids)
        init, gauge = canonical_start(self._starts.start(ids))
        if self.detector is None:
            result = self._estimate(dist, ids, self._estimator_config(), init, tuple(exclude))
        else:
            result = self._frame_with_evidence(now, dist, ids, init, exclude, latest)
        self.offsets.add(result, dist)
        if gauge is not None:
            result = gauge.restore(result)
        self._starts.keep(result)
        self.table.prune(now, self.config.max_age_s)
        return result

    def _estimator_config(self) -> EstimatorConfig:
        """The estimator configuration of a frame, with the pooled offset when the offset is ``auto``."""
        return self.offsets.config(self.config.estimator)

    def _evidence_estimator_config(self) -> EstimatorConfig:
        """The estimator configuration of a frame with evidence: the per-frame exclusions switched off (or
        left to the strong one-frame test); on a quiet frame (:attr:`FrameConfig.quiet_gate`) without
        the probes of a clean-looking frame that cannot reach the level threshold; with the nodes the
        detector follows refitted whatever the frame looks like (:attr:`EvidenceDetector.followed`). Derived
        once per configuration and set of followed nodes: the same objects every frame compare at once in
        a shared estimator's memo key."""
        base = self._estimator_config()
        if self._derived is None or self._derived[0] is not base:
            strong = self.config.strong_false_alarm
            if strong is None:
                derived = replace(base, max_exclusions=0, score_hypotheses=True)
            else:
                derived = replace(base, false_alarm=strong, score_hypotheses=True)
            evidence = self.config.evidence
            gated = derived
            if self.config.quiet_gate and evidence is not None:
                gated = replace(derived, probe_threshold=evidence.level_threshold)
            self._derived = (base, derived, gated)
            self._following.clear()
        detector = self.detector
        quiet = detector is not None and self.config.quiet_gate and detector.quiet()
        chosen = self._derived[2] if quiet else self._derived[1]
        followed = detector.followed if detector is not None else ()
        if not followed:
            return chosen
        return _derived(self._following, (quiet, followed), lambda: replace(chosen, follow=followed))

    def prepare(
        self,
        ids: Sequence[str],
        exclude: Sequence[str],
        dist: np.ndarray,
        latest: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> EstimateCall | None:
        """The estimator call (with what its frame evidence needs) that :meth:`frame` will make for ``ids``,
        ``exclude``, the snapshot ``dist`` and its newest measurements ``latest``, as long as nothing is
        recorded or estimated in between; None with :attr:`FrameConfig.repair` (its ranges are corrected in
        the frame)."""
        ids = tuple(ids)
        init, _ = canonical_start(self._starts.start(ids))
        if self.detector is None:
            return EstimateCall(dist, ids, self._estimator_config(), init, tuple(exclude))
        alarmed, outside = self._alarmed_and_outside(ids, exclude)
        if self.config.repair and alarmed and len(ids) >= 3:
            return None
        return EstimateCall(
            dist,
            ids,
            self._evidence_estimator_config(),
            init,
            (*alarmed, *outside),
            self._evidence_call(alarmed, outside, latest),
        )

    def _alarmed_and_outside(self, ids, exclude) -> tuple[list[str], list[str]]:
        """The detector's alarmed nodes among ``ids``, and the other nodes of ``exclude``."""
        assert self.detector is not None
        alarmed = [node for node in self.detector.alarmed if node in ids]
        outside = [node for node in dict.fromkeys(exclude) if node not in alarmed]
        return alarmed, outside

    def _evidence_call(self, alarmed, outside, latest) -> EvidenceCall:
        assert self.detector is not None
        return EvidenceCall(
            tuple(alarmed),
            tuple(outside),
            tuple(self.detector.bias(node) for node in alarmed),
            self.config.estimator.sigma,
            self._estimator_config().range_offset == AUTO,
            latest,
        )

    def _frame_with_evidence(self, now, dist, ids, init, exclude, latest) -> Estimate:
        detector = self.detector
        assert detector is not None
        config = self._evidence_estimator_config()
        alarmed, outside = self._alarmed_and_outside(ids, exclude)
        if self.config.repair and alarmed and len(ids) >= 3:
            corrected = check_distances(dist, ids).copy()
            for node in alarmed:
                k = ids.index(node)
                bias = detector.bias(node) or 0.0
                corrected[k, :] -= bias
                corrected[:, k] -= bias
                corrected[k, k] = 0.0
            result = self._estimate(corrected, ids, config, init, tuple(outside))
        else:
            result = self._estimate(dist, ids, config, init, (*alarmed, *outside))
        arguments = evidence_arguments(self._evidence_call(alarmed, outside, latest), dist, ids, result)
        if arguments is None:
            return result
        evidence = self._evidence(*arguments[0], **arguments[1])
        for node in result.excluded:
            if node not in alarmed and node not in outside and node in result.biases:
                detector.remember(node, result.biases[node], now)
        out = detector.update(now, evidence, n_nodes=len(ids))
        # The nodes alarmed now are excluded from the next frame on; this frame reports what it used.
        # (held alarms stay out of the fit but are not shown as excluded)
        held = set(detector.held)
        used = [node for node in alarmed if node not in out.released and node not in held]
        one_frame = [node for node in result.excluded if node not in alarmed and node not in outside]
        new = [node for node in out.new if node not in held]
        excluded = tuple(dict.fromkeys([*used, *new, *outside, *one_frame]))
        biases = {node: b for node, b in result.biases.items() if node in excluded}
        for node in used:
            if self.config.repair or node not in biases:
                biases[node] = out.biases.get(node, detector.bias(node) or 0.0)
        links = tuple(sorted({*result.links, *out.links}))
        links = tuple(link for link in links if not set(link) & set(excluded))
        scores = np.array(
            [
                out.scores.get(node, s)
                for node, s in zip(ids, np.asarray(result.scores, dtype=float).tolist(), strict=True)
            ]
        )
        return replace(result, excluded=excluded, biases=biases, links=links, scores=scores)


def to_record(t: float, result: Estimate) -> FrameRecord:
    """The docs/formats.md frame record of an estimate."""
    return FrameRecord(
        t=float(t),
        positions=result.position_map(),
        excluded=tuple(result.excluded),
        scores=result.score_map(),
        links=tuple(result.links),
        biases=dict(result.biases) or None,
        offset=float(result.offset),
    )


def warm_start(previous: dict[str, np.ndarray], ids: Sequence[str]) -> np.ndarray | None:
    """Start positions (N, 2) for ``ids`` from the previous frame's, or None when a node is new or the
    previous frame diverged (a diverged frame must not seed the next one)."""
    if not ids or not all(node in previous for node in ids):
        return None
    init = np.array([previous[node] for node in ids])
    return None if np.abs(init).max() > MAX_COORDINATE_M else init


@dataclass(frozen=True)
class StartGauge:
    """Where a warm start's canonical coordinates sit in the frame it came from: canonical point ``q`` is
    ``q @ axes.T + origin`` there."""

    origin: np.ndarray
    """(2,) the warm start's centroid."""
    axes: np.ndarray
    """(2, 2) rotation or reflection whose columns are the canonical x and y axes."""

    def restore(self, result: Estimate) -> Estimate:
        """``result`` (estimated from the canonical start) with its positions moved back into the frame of
        the warm start, which it then continues."""
        return replace(result, positions=result.positions @ self.axes.T + self.origin)


def canonical_start(init: np.ndarray | None) -> tuple[np.ndarray | None, StartGauge | None]:
    """A warm start ``init`` (N, 2) in canonical coordinates, and the gauge that moves an estimate from it
    back into ``init``'s frame; ``(init, None)`` when there is no 2-D warm start.

    A relative frame is free up to a rigid motion, and the refinement stays in the frame of its start: the
    shape it converges to does not depend on the start (to about 1e-14 m, measured), the frame does.
    Two agents whose estimates once differed (one took a frame without a late report) would otherwise
    carry frames centimetres apart, or mirrored, from then on, and with them different warm starts even
    once they hold the same ranges again. Canonical coordinates put the centroid at the origin and the
    first node on the +x axis, mirror so that the polygon through the nodes in their order turns
    counter-clockwise, and round to :data:`WARM_START_GRID_M`: the starts of such agents are equal again
    one frame after their inputs are, and so are their estimates. A frame's estimate then depends on its
    ranges and on the previous solution's shape only, and agents of one process holding the same ranges
    compute it once (:class:`agent.core.SharedEstimates`). The rounding (0.1 mm) is far below the ranging
    noise.
    """
    if init is None or init.ndim != 2 or init.shape[1] != 2 or not len(init):
        return init, None
    origin = init.sum(axis=0) / len(init)
    centred = init - origin
    x0, y0 = centred[0].tolist()
    radius = math.hypot(x0, y0)
    cos, sin = (x0 / radius, y0 / radius) if radius > 1e-3 else (1.0, 0.0)
    # mirrored so that the polygon through the nodes in their order turns counter-clockwise
    x, y = centred[:, 0], centred[:, 1]
    turn = float(x[:-1] @ y[1:] - x[1:] @ y[:-1] + x[-1] * y[0] - x[0] * y[-1])  # twice the signed area
    side = -1.0 if turn < 0 else 1.0
    axes = np.array([[cos, -side * sin], [sin, side * cos]])
    canonical = np.rint(centred @ axes / WARM_START_GRID_M) * WARM_START_GRID_M
    canonical += 0.0  # no negative zeros: equal starts are equal bytes
    return canonical, StartGauge(origin, axes)


def placed_positions(result: Estimate) -> dict[str, np.ndarray]:
    """The estimate's positions of the nodes it placed, by id (the next frame's warm start)."""
    placed = np.isfinite(result.positions).all(1)
    return {node: result.positions[k] for k, node in enumerate(result.ids) if placed[k]}
