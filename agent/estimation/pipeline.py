"""One estimation frame: ranges in, relative positions, anomaly scores and exclusions out.

Methods (:class:`Method`):

- ``mlat``: the paper's method as published. Layouts of all base pairs (Algorithm 1), aligned to their mean,
  then Algorithm 2: a node whose layouts carry a large error and whose removal shrinks the dispersion of
  the rest is excluded; positions are the mean of the layouts that do not rest on excluded nodes.
- ``mlat+refine`` (default): layouts only start the solution (robust median consensus); a least-squares fit
  over all ranges is tested node by node for one common bias (likelihood ratio, :func:`node_bias_test`),
  the most significant node is excluded, unless its evidence lives on one or two links only (then those
  links are reported instead), and the test is repeated. The remaining ranges are refined with a robust
  loss; excluded nodes are placed afterwards with a free bias of their own, so they cannot pull anyone.
- ``glrt``: the per-frame likelihood-ratio test alone: as ``mlat+refine`` without the link check, the
  reference every other detector is compared with.
- ``gd``: the paper's gradient-descent baseline: stress-loss gradient descent from the multilateration
  start, then a per-node residual test.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from functools import lru_cache

import numpy as np
from scipy.special import chdtri, gammaincinv, ndtri

from .detect import dispersion_scores, node_bias_test, realign_without, robust_sigma
from .errors import EstimationError
from .hypotheses import batch_fits, fit_batch, place_with_bias
from .layouts import align_layouts, build_layouts
from .refine import Fit, Loss, Solver, finite_values, fit


@unique
class Method(Enum):
    """Estimation and detection method."""

    MLAT = "mlat"
    MLAT_REFINE = "mlat+refine"
    GLRT = "glrt"
    GD = "gd"


AUTO = "auto"
"""Value of ``range_offset`` that asks for the common offset to be estimated."""


@dataclass(frozen=True)
class EstimatorConfig:
    """How a frame is estimated. Thresholds are in units of the range noise sigma."""

    method: Method = Method.MLAT_REFINE
    """Estimation and detection method."""
    sigma: float | None = None
    """Range noise standard deviation in metres; None estimates it from each frame's residuals."""
    range_offset: float | str = "auto"
    """Common range offset subtracted from every range (metres), or ``"auto"`` to estimate it with the
    positions (uncalibrated antenna delays read long on every pair; the node-bias tests then tell a node
    that reads long from all of them reading long)."""
    false_alarm: float = 1e-4
    """Per-frame probability of excluding a node of a fault-free swarm (``mlat+refine``)."""
    max_exclusions: int | None = None
    """Most nodes excluded per frame; None allows floor((N - 1) / 3), keeping at least 5 nodes."""
    link_tolerance: int = 3
    """A node is not excluded when dropping this many of its worst links explains its evidence."""
    link_margin: float = 2.0
    """A node is excluded only when one bias on all its links fits at most this much worse (in sigma^2 of
    residual sum of squares) than dropping its ``link_tolerance`` worst links."""
    uniform_threshold: float = 2.5
    """A node whose single bias leaves no link residual above this many sigma is a node fault."""
    link_threshold: float = 5.0
    """A link whose robust-fit residual exceeds this many sigma is reported as anomalous."""
    loss: Loss = Loss.HUBER
    """Loss of the final refinement."""
    loss_scale: float = 1.5
    """Scale of the robust loss, in sigma."""
    solver: Solver = Solver.NUMPY
    """Least-squares implementation."""
    min_baseline: float = 0.5
    """Shortest base pair used for layouts (metres)."""
    candidates: int = 8
    """``mlat+refine``: nodes tested with an exact refit when a frame looks anomalous."""
    max_bases: int | None = None
    """Layouts used to start ``mlat+refine`` (None: 3 N best-conditioned bases)."""
    mlat_error_threshold: float = 20.0
    """``mlat``: per-node layout error threshold, as a mean per-layout error in sigma^2."""
    mlat_dispersion_threshold: float = 2.5
    """``mlat``: threshold on the per-node dispersion drop, in sigma per node."""
    gd_threshold: float = 2.5
    """``gd``: threshold on a node's RMS residual, in sigma."""
    gd_iterations: int = 200
    """``gd``: gradient-descent iterations."""
    gd_step: float = 0.02
    """``gd``: gradient-descent step size."""
    score_hypotheses: bool = False
    """``mlat+refine``: where no (further) exclusion is allowed but the frame looks anomalous, still test the
    candidates with exact refits and report their scores (:attr:`Estimate.hypotheses`): evidence over
    frames judges them."""
    probe_threshold: float | None = None
    """With :attr:`score_hypotheses`: the z of the test the probes of a clean-looking frame feed (the
    level threshold of evidence over frames), below which their result makes no decision; a frame probes
    no node (:data:`PROBES`) when its fault-free fit cannot put one beyond it
    (:func:`probes_could_reach`). None: every clean-looking frame probes."""
    follow: tuple[str, ...] = ()
    """With :attr:`score_hypotheses`: nodes tested with an exact refit in every frame that excludes no
    (further) node, however clean it looks (the nodes evidence over frames suspects: a node biased from the
    first frame, at the edge, reads a z of 4-10 frame by frame, and a test every few frames is too few to
    persist)."""


@dataclass(frozen=True)
class Estimate:
    """The result of one frame."""

    ids: tuple[str, ...]
    """Node ids, in the order of the arrays."""
    positions: np.ndarray
    """(N, 2) positions in one relative frame; NaN for nodes that could not be placed."""
    excluded: tuple[str, ...]
    """Nodes judged anomalous, in the order they were excluded."""
    scores: np.ndarray
    """(N,) anomaly score per node (higher is more suspicious; |z| of the node-bias test for mlat+refine)."""
    sigma: float
    """Range noise used (given or estimated), metres."""
    offset: float
    """Common range offset in use, metres."""
    links: tuple[tuple[str, str], ...] = ()
    """Anomalous links judged apart from node faults."""
    biases: dict[str, float] = field(default_factory=dict)
    """Estimated range bias of excluded nodes (metres)."""
    method: Method = Method.MLAT_REFINE
    """Method that produced the estimate."""
    hypotheses: dict[str, float] = field(default_factory=dict)
    """With :attr:`EstimatorConfig.score_hypotheses`: the fitted bias of every node whose exact node-bias
    test was computed (its exact z is in :attr:`scores`), in metres."""
    hypothesis_noise: dict[str, float] = field(default_factory=dict)
    """For each node of :attr:`hypotheses`: the robust noise of the ranges its refit with its own bias
    leaves (metres). Where that alternative explains the frame, it is about the frame's noise."""
    node_offset: float | None = None
    """With an estimated offset and :attr:`EstimatorConfig.score_hypotheses`: the offset fitted jointly
    with the bias of the node whose exact test explains the most, when that test is beyond the frame's node
    threshold; None otherwise. The fault-free fit lends the offset part of any one node's bias (a quarter
    of it in a swarm of 8, where a node holds a quarter of the links); this one does not."""
    fault_free: Fit | None = field(default=None, repr=False, compare=False)
    """``mlat+refine`` and ``glrt``: the frame's first fault-free fit (linear loss, every link, the nodes
    not excluded beforehand), which the frame's evidence over frames reuses
    (:func:`agent.estimation.temporal.frame_evidence`); None otherwise."""

    def position_map(self) -> dict[str, tuple[float, float]]:
        """Placed nodes only, as plain tuples."""
        placed = np.isfinite(self.positions).all(axis=1).tolist()
        xy = self.positions[:, :2].tolist()
        return {node: (p[0], p[1]) for node, p, ok in zip(self.ids, xy, placed, strict=True) if ok}

    def score_map(self) -> dict[str, float]:
        """Finite scores by node id."""
        finite = np.isfinite(self.scores).tolist()
        return {node: s for node, s, ok in zip(self.ids, self.scores.tolist(), finite, strict=True) if ok}


def check_distances(dist: np.ndarray, ids: Sequence[str]) -> np.ndarray:
    """Validate and symmetrise a distance matrix (N, N); NaN marks a missing range.

    Raises:
        EstimationError: wrong shape, duplicate ids, negative or infinite ranges.
    """
    dist = np.asarray(dist, dtype=float)
    n = len(ids)
    if dist.shape != (n, n):
        raise EstimationError(f"distance matrix has shape {dist.shape}, expected ({n}, {n}) for {n} ids")
    if len(set(ids)) != n:
        raise EstimationError("node ids must be unique")
    if np.isinf(dist).any():
        raise EstimationError("distance matrix contains infinite ranges")
    if (dist < 0).any():
        raise EstimationError("distance matrix contains negative ranges")
    # the mean of the two directions where both were measured, else the one that was (a new array)
    missing = np.isnan(dist)
    sym = np.where(missing, dist.T, np.where(missing.T, dist, (dist + dist.T) / 2.0))
    np.fill_diagonal(sym, 0.0)
    return sym


def estimate(
    dist: np.ndarray,
    ids: Sequence[str],
    config: EstimatorConfig = EstimatorConfig(),
    init: np.ndarray | None = None,
    exclude: Sequence[str] = (),
) -> Estimate:
    """Estimate one frame.

    Args:
        dist: (N, N) measured ranges in metres, NaN where missing (symmetrised here).
        ids: N node ids.
        config: method and thresholds.
        init: optional (N, 2) start positions (e.g. the previous frame's), used by ``mlat+refine`` when
            finite for every node; otherwise the start comes from layouts.
        exclude: nodes already judged anomalous (e.g. by the swarm's vote or accumulated evidence): their
            ranges do not enter the others' positions. ``mlat+refine`` and ``glrt`` still place them with
            a bias of their own; ``mlat`` and ``gd`` leave them unplaced.
    """
    ids = tuple(ids)
    dist = check_distances(dist, ids)
    n = len(ids)
    offset = 0.0 if config.range_offset == AUTO else float(config.range_offset)
    if config.range_offset != AUTO and not np.isfinite(offset):
        raise EstimationError(f"range offset must be finite or 'auto', got {config.range_offset!r}")
    unknown = set(exclude) - set(ids)
    if unknown:
        raise EstimationError(f"cannot exclude unknown nodes {sorted(unknown)}")
    forced = [ids.index(node) for node in dict.fromkeys(exclude)]
    if n < 3:
        return _trivial(dist, ids, config, offset)
    if forced and config.method in (Method.MLAT, Method.GD):
        dist = dist.copy()
        dist[forced, :] = np.nan
        dist[:, forced] = np.nan
        np.fill_diagonal(dist, 0.0)
    if config.method is Method.MLAT:
        return _estimate_mlat(dist - offset, ids, config, offset)
    if config.method is Method.GD:
        return _estimate_gd(dist - offset, ids, config, offset)
    return _estimate_refine(dist, ids, config, init, forced)


def _trivial(dist, ids, config, offset) -> Estimate:
    n = len(ids)
    pos = np.full((n, 2), np.nan)
    if n >= 1:
        pos[0] = 0.0
    if n == 2 and np.isfinite(dist[0, 1]):
        pos[1] = (max(dist[0, 1] - offset, 0.0), 0.0)
    sigma = config.sigma or 0.0
    return Estimate(ids, pos, (), np.zeros(n), sigma, offset, method=config.method)


MIN_LINKS = 3
"""Ranges a node needs to other placed nodes to be placed itself (two leave a mirror ambiguity, except
in a swarm of three)."""


def _placeable(dist: np.ndarray, nodes: list[int]) -> list[int]:
    """The nodes that keep at least :data:`MIN_LINKS` ranges among themselves (pruned repeatedly)."""
    keep = list(nodes)
    while keep:
        every = len(keep) == len(dist) and keep == list(range(len(dist)))  # (the usual frame: no sub-matrix)
        sub = np.isfinite(dist if every else dist[np.ix_(keep, keep)])
        degree = sub.sum(1) - 1
        need = min(MIN_LINKS, len(keep) - 1)  # a triangle has no mirror ambiguity to resolve
        if (degree >= need).all():
            break
        keep = [k for k, d in zip(keep, degree, strict=True) if d >= need]
    return keep


def _default_max_exclusions(n: int, config: EstimatorConfig) -> int:
    limit = (n - 1) // 3 if config.max_exclusions is None else config.max_exclusions
    return max(0, min(limit, n - 5))


# ----------------------------------------------------------------------------------------------- mlat


def _estimate_mlat(dist, ids, config, offset) -> Estimate:
    n = len(ids)
    layouts = build_layouts(dist, min_baseline=config.min_baseline)
    alignment = align_layouts(layouts)
    sigma = config.sigma if config.sigma is not None else _mlat_sigma(alignment)
    excluded: list[int] = []
    current = alignment
    scores = np.zeros(n)
    for _ in range(_default_max_exclusions(n, config)):
        if len(current.layouts.bases) < 2:
            break
        ev = dispersion_scores(current, n)
        per_layout = ev.layout_error / max(n - 1, 1) / sigma**2
        drop = ev.dispersion_drop / n / sigma
        candidate = (per_layout > config.mlat_error_threshold) & (drop > config.mlat_dispersion_threshold)
        candidate[excluded] = False
        if not excluded:
            scores = drop
        if not candidate.any():
            break
        worst = int(np.argmax(np.where(candidate, drop, -np.inf)))
        excluded.append(worst)
        current = realign_without(layouts, set(excluded))
    positions = current.consensus
    return Estimate(
        ids, positions, tuple(ids[k] for k in excluded), scores, sigma, offset, method=Method.MLAT
    )


def _mlat_sigma(alignment) -> float:
    if len(alignment.errors) == 0:
        return 0.05
    return max(0.01, float(np.sqrt(np.median(alignment.errors))))


# ------------------------------------------------------------------------------------------------- gd


def gradient_descent(dist: np.ndarray, start: np.ndarray, step: float, iterations: int) -> np.ndarray:
    """Plain gradient descent on the stress loss ``sum (d_ij - |p_i - p_j|)^2`` (the paper's baseline)."""
    pos = start.copy()
    known = np.isfinite(dist) & ~np.eye(len(dist), dtype=bool)
    target = np.where(known, dist, 0.0)
    for _ in range(iterations):
        diff = pos[:, None, :] - pos[None, :, :]
        d = np.linalg.norm(diff, axis=-1)
        safe = np.where(d > 1e-9, d, 1.0)
        coef = np.where(known, (d - target) / safe, 0.0)
        grad = 2.0 * np.einsum("ij,ijk->ik", coef, diff)
        pos = pos - step * grad / max(known.sum(1).max(), 1)
    return pos


def _estimate_gd(dist, ids, config, offset) -> Estimate:
    n = len(ids)
    alignment = align_layouts(build_layouts(dist, min_baseline=config.min_baseline))
    start = alignment.consensus
    placed = np.isfinite(start).all(1)
    pos = np.full((n, 2), np.nan)
    if placed.sum() >= 2:
        sub = dist[np.ix_(placed, placed)]
        pos[placed] = gradient_descent(sub, start[placed], config.gd_step, config.gd_iterations)
    diff = pos[:, None, :] - pos[None, :, :]
    resid = dist - np.linalg.norm(diff, axis=-1)
    known = np.isfinite(resid) & ~np.eye(n, dtype=bool)
    sq = np.where(known, resid**2, 0.0)
    rms = np.sqrt(sq.sum(1) / np.maximum(known.sum(1), 1))
    iu = np.triu_indices(n, 1)
    all_resid = resid[iu][np.isfinite(resid[iu])]
    sigma = config.sigma if config.sigma is not None else robust_sigma(all_resid, 2 * int(placed.sum()) - 3)
    scores = np.where(placed, rms / sigma, np.nan)
    excluded = ()
    if _default_max_exclusions(n, config) > 0 and np.nanmax(scores, initial=0.0) > config.gd_threshold:
        excluded = (ids[int(np.nanargmax(scores))],)
    return Estimate(ids, pos, excluded, np.nan_to_num(scores), sigma, offset, method=Method.GD)


# -------------------------------------------------------------------------------------------- refine


@lru_cache(maxsize=256)
def node_threshold(n: int, false_alarm: float) -> float:
    """Two-sided z threshold of the node-bias test with a Bonferroni correction over ``n`` nodes."""
    return float(-ndtri(false_alarm / (2 * max(n, 1))))  # the normal's upper quantile


def _start_positions(dist, config, init):
    n = dist.shape[0]
    if init is not None:
        init = np.asarray(init, dtype=float)
        if init.shape == (n, 2) and np.isfinite(init).all():
            return init
    max_bases = config.max_bases if config.max_bases is not None else 3 * n
    layouts = build_layouts(dist, min_baseline=config.min_baseline, max_bases=max_bases)
    if len(layouts.bases) == 0:
        layouts = build_layouts(dist, min_baseline=0.0, min_height=0.0)
    return align_layouts(layouts, robust=True).consensus


def _estimate_refine(dist, ids, config, init, forced=()) -> Estimate:
    n = len(ids)
    auto = config.range_offset == AUTO
    offset_arg = None if auto else float(config.range_offset)
    start = _start_positions(dist, config, init)
    active = _placeable(dist, np.flatnonzero(np.isfinite(start).all(1)).tolist())
    if len(active) < 3:
        return _trivial(dist, ids, config, 0.0 if auto else float(config.range_offset))
    scale_sigma = config.sigma if config.sigma is not None else 0.05

    def fault_free(nodes, drop=None, loss=Loss.LINEAR, sigma=scale_sigma, x0=start):
        return fit(
            dist,
            x0,
            nodes=np.array(nodes),
            scale=config.loss_scale * sigma,
            loss=loss,
            offset=offset_arg,
            drop=drop,
            solver=config.solver,
        )

    def fault_free_bias(nodes, candidates, x0, offset_now):
        # Re-place each candidate against the others with a free bias first: the fault-free fit has
        # moved it to absorb its bias, and a joint fit from there can stall in a local minimum.
        placed, bias = place_with_bias(dist, x0, candidates, offset_now, x0[candidates])
        starts = np.repeat(x0[None], len(candidates), axis=0)
        starts[np.arange(len(candidates)), candidates] = placed
        if config.solver is Solver.NUMPY and batch_fits(len(nodes), offset_arg is None):
            return fit_batch(
                dist, starts, nodes=nodes, offset=offset_arg, bias_nodes=candidates, bias_init=bias
            )
        return [
            fit(
                dist,
                start,
                nodes=np.array(nodes),
                scale=config.loss_scale * scale_sigma,
                loss=Loss.LINEAR,
                offset=offset_arg,
                bias_nodes=(node,),
                bias_init=None if np.isnan(b) else (float(b),),
                solver=config.solver,
            )
            for node, start, b in zip(candidates, starts, bias, strict=True)
        ]

    def link_trials(nodes, drops, flagged, x0):
        """``trials(count)``: (links, fit without them) for each set of ``count`` links in ``drops``; one
        batch for every count when the frame is small enough, else fitted when asked for."""
        if config.solver is Solver.NUMPY and batch_fits(len(nodes), offset_arg is None) and len(drops) > 1:
            flat = [(count, d) for count in sorted(drops) for d in drops[count]]
            fits = fit_batch(
                dist,
                np.repeat(x0[None], len(flat), axis=0),
                nodes=nodes,
                offset=offset_arg,
                drops=[flagged | d for _, d in flat],
            )
            done: dict[int, list] = {}
            for (count, d), f in zip(flat, fits, strict=True):
                done.setdefault(count, []).append((d, f))
            return done.__getitem__
        return lambda count: [(d, fault_free(nodes, drop=flagged | d, x0=x0)) for d in drops[count]]

    excluded: list[int] = [k for k in forced if k in active]
    guesses: dict[int, np.ndarray] = {k: start[k].copy() for k in excluded}
    remaining = [k for k in active if k not in excluded]
    if len(remaining) < 3:
        return _trivial(dist, ids, config, 0.0 if auto else float(config.range_offset))
    result = first = fault_free(remaining)
    params = 2 * len(remaining) - 3 + int(auto)
    unit_z = _UnitBiasTest(auto)
    sigma = config.sigma if config.sigma is not None else _frame_sigma(result, params, auto, unit_z)
    threshold = node_threshold(len(active), config.false_alarm)
    scores = np.zeros(n)
    hypotheses: dict[str, float] = {}
    hypothesis_noise: dict[str, float] = {}
    node_offset: float | None = None
    flagged: set[tuple[int, int]] = set()
    limit = min(_default_max_exclusions(n, config) + len(excluded), max(0, len(active) - 5))
    for _ in range(limit + 1):
        z = np.abs(finite_values(unit_z(result) / sigma))
        z[excluded] = 0.0
        dof = len(result.pairs) - (2 * len(result_nodes(result)) - 3) - int(auto)
        suspicious = dof > 0 and result.rss / sigma**2 > rss_threshold(dof, config.false_alarm)
        if len(excluded) >= limit or not (suspicious or z.max(initial=0.0) > threshold):
            loose = (
                config.score_hypotheses
                and dof > 0
                and (
                    result.rss / sigma**2 > rss_threshold(dof, HYPOTHESIS_FALSE_ALARM)
                    or z.max(initial=0.0) > node_threshold(len(active), HYPOTHESIS_FALSE_ALARM)
                )
            )
            probe = config.probe_threshold is None or probes_could_reach(
                result.rss / sigma**2, dof, config.probe_threshold
            )
            followed = _followed(config.follow, ids, result_nodes(result), excluded)
            if config.score_hypotheses and (loose or probe or followed):
                # No exclusion allowed, but a detector over frames judges the exact tests' scores: those
                # of the candidates when the frame looks anomalous, else of a few nodes probed in turn (a
                # node at the edge that moved out to hide a bias it has had from the start leaves the
                # frame looking clean), and of the nodes it follows.
                if loose:
                    ranking, count = z.copy(), config.candidates
                elif probe:
                    ranking, count = _probes(dist, result_nodes(result), excluded, n), PROBES
                else:
                    ranking, count = np.zeros(n), 0
                if followed:
                    ranking[followed] = ranking.max(initial=0.0) + 1.0
                    count += len(followed)
                best, best_fit, tested_z, tested, noises = _best_node_hypothesis(
                    ranking, result, fault_free_bias, sigma, count
                )
                if auto and best is not None and tested_z[best] > threshold:
                    node_offset = float(best_fit.offset)
                z = np.where(_members(n, tested), tested_z, z)
                hypotheses = {ids[k]: bias for k, bias in tested.items()}
                hypothesis_noise = {ids[k]: noise for k, noise in noises.items()}
            scores = np.where(_members(n, excluded), scores, z)
            break
        # The linearised test ranks the candidates; exact refits with each candidate's own bias decide,
        # since a node at the edge can hide its bias from the linearisation by moving outward.
        worst, node_fit, z, _, _ = _best_node_hypothesis(z, result, fault_free_bias, sigma, config.candidates)
        scores = np.where(_members(n, excluded), scores, z)
        if worst is None or z[worst] <= threshold:
            break
        link_explains = None
        tolerance = 0 if config.method is Method.GLRT else config.link_tolerance
        # Links already dropped for this node count against its tolerance: one explanation of a few bad
        # links after another would otherwise take every link of a faulty node for NLOS.
        tolerance = max(0, tolerance - sum(1 for link in flagged if worst in link))
        reads_short = node_fit.biases.get(worst, 0.0) < -2.0 * sigma
        nodes_now = result_nodes(result)
        # Links to drop, by how many: any single link, not only the node's own (one bad link elsewhere
        # also bends the fit), then the node's worst two, three, ...
        singles = {frozenset(_worst_links(result, worst, 1))}
        singles |= {frozenset({link}) for link in _global_worst_links(result, flagged, 3)}
        drops = {1: [set(c) for c in singles]}
        drops.update({count: [_worst_links(result, worst, count)] for count in range(2, tolerance + 1)})
        trials = link_trials(nodes_now, drops, flagged, result.positions)
        for count in range(1, tolerance + 1):
            worst_links, link_fit = min(trials(count), key=lambda item: item[1].rss)
            # Dropping k links costs k parameters, the node's bias one: the links win unless the bias
            # fits clearly better, since one frame cannot tell a peripheral node's bias from k bad links.
            fits = link_fit.rss + (count - 1) * config.link_margin * sigma**2 <= node_fit.rss + (
                config.link_margin * sigma**2
            )
            # Non-line-of-sight only lengthens ranges: when the node reads short and the dropped links
            # would have to read short as well, they are no explanation (this keeps negative node
            # biases, e.g. a reply timer running fast, visible).
            if fits and reads_short and _dropped_link_bias(dist, link_fit, worst_links) < -2.0 * sigma:
                fits = False
            if fits:
                link_explains = (worst_links, link_fit)
                break
        if link_explains is not None:
            # A few links explain the evidence as well as one bias on all of the node's links:
            # a link fault (e.g. NLOS), not a node fault.
            flagged |= link_explains[0]
            result = link_explains[1]
            continue
        excluded.append(worst)
        guesses[worst] = result.positions[worst].copy()
        remaining = [k for k in result_nodes(result) if k != worst]
        result = fault_free(remaining, drop=flagged, x0=result.positions)
    # Final refinement over the remaining ranges with a robust loss.
    honest = result_nodes(result)
    final = fault_free(honest, drop=flagged, loss=config.loss, sigma=sigma, x0=result.positions)
    links = set(flagged)
    z_links = final.residuals / sigma
    for a, b in final.pairs[np.abs(z_links) > config.link_threshold].tolist():
        links.add((a, b))
    positions = final.positions.copy()
    biases: dict[str, float] = {}
    for k in excluded:
        placed, bias = _place_with_bias(dist, positions, k, final.offset, guesses[k])
        positions[k] = placed
        if bias is not None:
            biases[ids[k]] = bias
    return Estimate(
        ids,
        positions,
        tuple(ids[k] for k in excluded),
        scores,
        sigma,
        final.offset,
        links=tuple(sorted((ids[a], ids[b]) for a, b in links)),
        biases=biases,
        method=config.method,
        hypotheses=hypotheses,
        hypothesis_noise=hypothesis_noise,
        node_offset=node_offset,
        fault_free=first,
    )


def _members(n: int, nodes) -> np.ndarray:
    """(n,) mask of the node indices in ``nodes``."""
    mask = np.zeros(n, bool)
    mask[list(nodes)] = True
    return mask


PROBES = 2
"""Nodes a clean-looking frame tests exactly, with :attr:`EstimatorConfig.score_hypotheses`."""


def _followed(follow: Sequence[str], ids: Sequence[str], fitted: list[int], excluded: list[int]) -> list[int]:
    """The indices of the :attr:`EstimatorConfig.follow` nodes that the fit placed and that are not
    excluded."""
    if not follow:
        return []
    placed = set(fitted) - set(excluded)
    return [k for k in (ids.index(node) for node in follow if node in ids) if k in placed]


def _probes(dist: np.ndarray, nodes: list[int], excluded: list[int], n: int) -> np.ndarray:
    """A ranking (n,) that puts :data:`PROBES` of the fitted, non-excluded ``nodes`` first, chosen from the
    frame's ranges (so agents holding the same ranges probe the same nodes, and consecutive frames other
    ones)."""
    pool = [k for k in nodes if k not in excluded]
    ranking = np.zeros(n)
    if not pool:
        return ranking
    finite = dist[np.isfinite(dist)]
    start = int(np.floor(float(finite.sum()) * 1e4)) % len(pool) if len(finite) else 0
    for i in range(min(PROBES, len(pool))):
        ranking[pool[(start + i) % len(pool)]] = 1.0
    return ranking


HYPOTHESIS_FALSE_ALARM = 1e-2
"""With :attr:`EstimatorConfig.score_hypotheses`: the per-frame false-alarm rate of the gate on the exact
node-bias tests (they exclude nobody; the detector over frames that judges them asks for persistence)."""


class _UnitBiasTest:
    """:func:`node_bias_test`'s z of a fit at unit noise, kept for the last fit asked about: the test at
    noise ``sigma`` is that z divided by ``sigma``, the division the test itself ends with (bit for bit),
    so the frame's noise estimate and its first test share one assembly."""

    def __init__(self, estimated_offset: bool) -> None:
        self.estimated_offset = estimated_offset
        self._last: tuple[Fit, np.ndarray] | None = None

    def __call__(self, result: Fit) -> np.ndarray:
        if self._last is None or self._last[0] is not result:
            self._last = (result, node_bias_test(result, 1.0, self.estimated_offset).z)
        return self._last[1]


def _frame_sigma(
    result: Fit, params: int, estimated_offset: bool, unit_z: _UnitBiasTest | None = None
) -> float:
    """The frame's range noise from its fault-free fit: the robust spread of the residuals, and of those
    left once the links of the node with the strongest linearised bias are set aside, whichever is lower
    (a faulty node's links, a quarter of all in a swarm of 8, would otherwise inflate the noise and so
    hide the fault itself)."""
    sigma = robust_sigma(result.residuals, params)
    unit_z = unit_z if unit_z is not None else _UnitBiasTest(estimated_offset)
    z = np.abs(finite_values(unit_z(result) / sigma))
    if not len(z) or z.max() <= 0.0:
        return sigma
    top = int(np.argmax(z))
    keep = ~(result.pairs == top).any(1)
    if keep.sum() < 6:
        return sigma
    return min(sigma, robust_sigma(result.residuals[keep], max(0, params - 2)))


def _best_node_hypothesis(z, result, fault_free_bias, sigma, candidates):
    """Exact likelihood-ratio test of the ``candidates`` nodes ranked highest by the linearised test.

    Returns the node whose own bias explains the most, its fit, ``z`` with the exact signed-root
    likelihood ratios filled in for the candidates, each candidate's fitted bias, and the robust noise
    of the ranges each candidate's refit leaves.
    """
    z = z.copy()
    ranked = [int(k) for k in np.argsort(-z)[:candidates] if z[k] > 0]
    if not ranked:
        return None, None, z, {}, {}
    trials = fault_free_bias(result_nodes(result), np.array(ranked), result.positions, result.offset)
    best = (None, None)
    biases: dict[int, float] = {}
    noises: dict[int, float] = {}
    params = 2 * len(result_nodes(result)) - 3 + 1
    for k, trial in zip(ranked, trials, strict=True):
        # the noise as the alternative leaves it, when lower: a node bias that the fault-free fit spread
        # over every link (through the common offset, say) inflates the fault-free residuals
        left = robust_sigma(trial.residuals, params)
        scale = min(sigma, left)
        z[k] = float(np.sqrt(max(result.rss - trial.rss, 0.0)) / scale)
        biases[k] = float(trial.biases.get(k, 0.0))
        noises[k] = float(left)
        if best[1] is None or trial.rss < best[1].rss:
            best = (k, trial)
    return best[0], best[1], z, biases, noises


def probes_could_reach(rss: float, dof: int, z: float) -> bool:
    """Whether an exact node-bias test of a fault-free fit with residual sum of squares ``rss`` (in sigma^2,
    over ``dof`` degrees of freedom) could reach ``z``.

    The test's z is ``sqrt(rss - rss_alt) / scale``, ``rss_alt`` that of the fit with the node's own bias
    (``dof - 1`` degrees of freedom), ``scale`` the frame's noise (or the alternative's, when lower). With
    no fault, ``rss_alt`` falls below its chi-square quantile at :data:`HYPOTHESIS_FALSE_ALARM` (the
    false-alarm budget of the gate on the candidates' exact tests, :func:`rss_threshold`) in that share of
    frames only, so the test reaches ``z`` only when ``rss`` exceeds that quantile plus ``z^2``. Below it
    the probes are skipped: what they would report stays within the threshold (up to that budget, and to
    a noise of the alternative below the frame's)."""
    if dof <= 1:
        return True
    return rss > rss_floor(dof - 1, HYPOTHESIS_FALSE_ALARM) + z * z


@lru_cache(maxsize=1024)
def rss_floor(dof: int, false_alarm: float) -> float:
    """Chi-square quantile that a fault-free fit's residual sum of squares (in sigma^2) falls below rarely."""
    return float(2.0 * gammaincinv(dof / 2, false_alarm))  # the chi-square's lower quantile


@lru_cache(maxsize=1024)
def rss_threshold(dof: int, false_alarm: float) -> float:
    """Chi-square quantile that a fault-free frame's residual sum of squares (in sigma^2) exceeds rarely."""
    return float(chdtri(dof, false_alarm))  # the chi-square's upper quantile


def result_nodes(result: Fit) -> list[int]:
    """Indices of the nodes a fit placed."""
    return list(result.fitted)


def _dropped_link_bias(dist, result: Fit, links) -> float:
    """Smallest implied bias (measured minus fitted range) of links a fit left out, in metres."""
    pos = result.positions
    values = [
        dist[a, b] - result.offset - float(np.linalg.norm(pos[a] - pos[b]))
        for a, b in links
        if np.isfinite(pos[a]).all() and np.isfinite(pos[b]).all()
    ]
    return min(values, default=0.0)


def _global_worst_links(result: Fit, flagged, count: int) -> list[tuple[int, int]]:
    """The ``count`` links with the largest residuals of a fit, among those not yet flagged."""
    order = np.argsort(-np.abs(result.residuals))
    out = []
    for k in order:
        link = (int(result.pairs[k, 0]), int(result.pairs[k, 1]))
        if link not in flagged:
            out.append(link)
        if len(out) == count:
            break
    return out


def _worst_links(result: Fit, node: int, count: int) -> set[tuple[int, int]]:
    mine = np.nonzero((result.pairs == node).any(1))[0]
    order = mine[np.argsort(-np.abs(result.residuals[mine]))][:count]
    return {(int(result.pairs[k, 0]), int(result.pairs[k, 1])) for k in order}


def _place_with_bias(dist, positions, node, offset, guess):
    """One node placed with a free range bias (see :func:`agent.estimation.hypotheses.place_with_bias`);
    ``bias`` is None when the node ranges to fewer than 3 placed nodes."""
    placed, bias = place_with_bias(dist, positions, [node], offset, np.asarray(guess, float)[None])
    return placed[0], (None if np.isnan(bias[0]) else float(bias[0]))
