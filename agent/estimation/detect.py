"""Anomaly scores for nodes: the paper's dispersion test and the likelihood-ratio test of a node bias.

Both are pure functions of a distance matrix and estimates derived from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .layouts import Alignment, Layouts, align_layouts
from .refine import _DENSE_MAX_SIZE, Fit, _unit_vectors, einsum, link_sums, normal_equations, solve


@dataclass(frozen=True)
class DispersionScores:
    """Algorithm 2 of the paper, per node."""

    layout_error: np.ndarray
    """(N,) sum of the per-layout errors of the layouts the node is a base of, in m^2."""
    dispersion_drop: np.ndarray
    """(N,) total dispersion of node positions over layouts minus the same without the node's layouts (m)."""


def total_dispersion(aligned: np.ndarray, keep: np.ndarray) -> float:
    """Sum over nodes of the RMS distance of a node's aligned positions to their mean (the paper's sd)."""
    pts = aligned[keep]
    if len(pts) < 2:
        return 0.0
    ok = ~np.isnan(pts[..., 0])
    count = ok.sum(0)
    mean = np.where(ok[..., None], pts, 0.0).sum(0) / np.maximum(count, 1)[:, None]
    sq = np.where(ok, np.sum((pts - mean) ** 2, axis=-1), 0.0).sum(0)
    per_node = np.sqrt(sq / np.maximum(count, 1))
    return float(per_node[count > 1].sum())


def dispersion_scores(alignment: Alignment, n: int) -> DispersionScores:
    """The paper's Algorithm 2 evidence for every node at once.

    For each node i: ``e_i`` = sum of the least-squares errors of the layouts that use i as a base, and the
    drop of the total dispersion (:func:`total_dispersion`) when those layouts are removed.
    """
    bases = alignment.layouts.bases
    errors = alignment.errors
    aligned = alignment.layouts.points
    layout_error = np.zeros(n)
    np.add.at(layout_error, bases[:, 0], errors)
    np.add.at(layout_error, bases[:, 1], errors)
    drop = np.zeros(n)
    if len(bases) == 0:
        return DispersionScores(layout_error, drop)
    sd = _dispersion_without(aligned, bases, n)
    without = sd[1:]
    usable = (bases[:, 0, None] != np.arange(n)) & (bases[:, 1, None] != np.arange(n))
    kept = usable.sum(0)
    drop = np.where(kept > 0, sd[0] - np.where(kept >= 2, without, 0.0), 0.0)
    return DispersionScores(layout_error, drop)


def _dispersion_without(aligned: np.ndarray, bases: np.ndarray, n: int) -> np.ndarray:
    """(1 + n,) :func:`total_dispersion` of all layouts, then of the layouts that avoid each node as a base.

    Sums of counts, coordinates and squared coordinates over the layouts a node is a base of are subtracted
    from the sums over all layouts, so every leave-one-node-out dispersion costs O(N) instead of a pass over
    all layouts. Coordinates are centred on the mean over all layouts first to keep the one-pass variance
    accurate.
    """
    b = len(bases)
    ok = ~np.isnan(aligned[..., 0])
    okf = ok.astype(float)
    count = okf.sum(0)
    centre = np.where(ok[..., None], aligned, 0.0).sum(0) / np.maximum(count, 1)[:, None]
    pts = np.where(ok[..., None], aligned - centre, 0.0)
    sq = einsum("bnk,bnk->bn", pts, pts)
    member = np.zeros((n, b))
    member[bases[:, 0], np.arange(b)] = 1.0
    member[bases[:, 1], np.arange(b)] = 1.0
    # Row 0: every layout; row 1 + i: every layout minus those with node i in the base.
    counts = np.vstack([count, count - member @ okf])
    s1 = np.concatenate([pts.sum(0)[None], pts.sum(0)[None] - einsum("ib,bnk->ink", member, pts)])
    s2 = np.vstack([sq.sum(0), sq.sum(0) - member @ sq])
    safe = np.maximum(counts, 1)
    var = np.maximum(s2 - einsum("ink,ink->in", s1, s1) / safe, 0.0) / safe
    per_node = np.where(counts > 1.5, np.sqrt(var), 0.0)
    layouts_kept = np.concatenate([[b], b - member.sum(1)])
    return np.where(layouts_kept >= 2, per_node.sum(1), 0.0)


def realign_without(layouts: Layouts, excluded: set[int], robust: bool = False) -> Alignment:
    """Align again the layouts whose base avoids every excluded node."""
    bases = layouts.bases
    keep = ~np.isin(bases, list(excluded)).any(1) if excluded else np.ones(len(bases), bool)
    return align_layouts(Layouts(bases[keep], layouts.points[keep]), robust=robust)


@dataclass(frozen=True)
class BiasTest:
    """Linearised likelihood-ratio (score) test of "all links of node j share one bias", per node."""

    z: np.ndarray
    """(N,) estimated bias over its standard error (signed; NaN for nodes outside the fit)."""
    bias: np.ndarray
    """(N,) estimated bias in metres (positive: the node's ranges read long)."""


def node_bias_test(result: Fit, sigma: float, estimated_offset: bool) -> BiasTest:
    """Score every node's common-bias hypothesis against the fault-free fit ``result``.

    At the weighted least-squares optimum ``J^T W r = 0``, so adding a bias column ``a_j`` (1 on the links of
    node j) reduces the weighted residual sum of squares, to first order, by
    ``(a^T W r)^2 / (a^T W a - a^T W J (J^T W J)^+ J^T W a)``. Divided by sigma^2 this is the
    generalised likelihood-ratio statistic, chi-square with one degree of freedom under no fault; its signed
    square root is returned as ``z`` together with the bias estimate. All nodes are tested with one
    assembled normal matrix, never by refitting.
    """
    n = result.positions.shape[0]
    pairs = result.pairs
    z = np.full(n, np.nan)
    bias = np.full(n, np.nan)
    if len(pairs) == 0:
        return BiasTest(z, bias)
    present = np.zeros(n, bool)
    present[pairs.reshape(-1)] = True
    nodes = np.flatnonzero(present)  # np.unique(pairs)
    local = np.full(n, -1)
    local[nodes] = np.arange(len(nodes))
    lp = local[pairs]
    pos = result.positions[nodes]
    _, unit = _unit_vectors(pos, lp)
    indicator = _indicator_columns(lp, len(nodes), estimated_offset)
    if 2 * len(nodes) + indicator.shape[1] <= _DENSE_MAX_SIZE:
        normal, grad = normal_equations(pos, lp, unit, indicator, result.weights, result.residuals)
    else:
        normal, grad = _indicator_normal_equations(lp, len(nodes), unit, indicator, result, estimated_offset)
    k0 = 2 * len(nodes) + int(estimated_offset)
    h = normal[:k0, :k0].copy()
    h.flat[:: k0 + 1] += 1e-9 * h.trace() / k0 + 1e-12
    cross = normal[:k0, k0:]
    explained = einsum("ij,ij->j", cross, solve(h, cross))
    own = normal[k0:, k0:].diagonal()
    info = own - explained
    score = grad[k0:]
    ok = info > 1e-9 * own.max(initial=1.0)
    b = np.where(ok, score / np.where(ok, info, 1.0), 0.0)
    zz = np.where(ok, b * np.sqrt(np.where(ok, info, 0.0)) / sigma, 0.0)
    z[nodes] = zz
    bias[nodes] = b
    return BiasTest(z, bias)


def _indicator_columns(lp: np.ndarray, n_nodes: int, estimated_offset: bool) -> np.ndarray:
    """(M, k) Jacobian columns of the offset (when estimated) and of one bias per node: the columns
    ``_extra_columns(lp, n_nodes, np.arange(n_nodes), estimated_offset)`` of the refit, each link's two
    ends set directly."""
    m = len(lp)
    first = int(estimated_offset)
    columns = np.zeros((m, first + n_nodes))
    if first:
        columns[:, 0] = 1.0
    rows = np.arange(m)
    columns[rows, first + lp[:, 0]] = 1.0
    columns[rows, first + lp[:, 1]] = 1.0
    return columns


def _indicator_normal_equations(lp, n_nodes, unit, indicator, result: Fit, estimated_offset: bool):
    """``J^T W J`` and ``J^T W r`` of a fit extended by one bias column per node (the ``indicator``
    columns after the optional offset), as :class:`agent.estimation.refine.NormalAssembler` assembles them
    for large systems, bit for bit, without summing every node's terms over every column.

    Node ``a``'s entry in a bias column sums the terms ``w e u`` of its links: in its own column (and the
    offset's) every link contributes ``w u``, the same sum; in node ``b``'s column only the link ``(a, b)``
    does (the others add zeros to the zero start), so that entry is ``0 + w u`` (``0 - w u`` on the link's
    second node).
    """
    weights, resid = result.weights, result.residuals
    n2 = 2 * n_nodes
    size = n2 + indicator.shape[1]
    first = n2 + int(estimated_offset)  # column of node 0's bias
    base = link_sums(lp, n_nodes, 1)
    small_normal = np.zeros((n2 + 1, n2 + 1))
    small_grad = np.zeros(n2 + 1)
    base.assemble(weights, unit, resid, np.ones((len(lp), 1)), small_normal, small_grad)
    normal = np.zeros((size, size))
    grad = np.zeros(size)
    normal[:n2, :n2] = small_normal[:n2, :n2]
    grad[:n2] = small_grad[:n2]
    own = small_normal[:n2, n2]  # (2 N,) each coordinate's sum of w u over its node's links
    coordinate = np.arange(n2)
    columns = [first + coordinate // 2]
    if estimated_offset:
        columns.append(np.full(n2, n2))
    wu = weights[:, None] * unit  # (M, 2): w u of each link, as (w * 1) u
    i2, j2 = 2 * lp[:, 0], 2 * lp[:, 1]
    rows = np.concatenate([i2, i2 + 1, j2, j2 + 1, *(coordinate for _ in columns)])
    cols = np.concatenate(
        [*(first + lp[:, 1] for _ in range(2)), *(first + lp[:, 0] for _ in range(2)), *columns]
    )
    values = np.concatenate(
        [0.0 + wu[:, 0], 0.0 + wu[:, 1], 0.0 - wu[:, 0], 0.0 - wu[:, 1], *(own for _ in columns)]
    )
    normal[rows, cols] = values
    normal[cols, rows] = values
    we = weights[:, None] * indicator
    normal[n2:, n2:] = we.T @ indicator
    grad[n2:] = we.T @ resid
    return normal, grad


def median(values: np.ndarray) -> float:
    """:func:`numpy.median` of 1-D ``values``, bit for bit, without its overhead: the middle order
    statistic (the mean of the middle two for an even count) of one partition."""
    values = np.asarray(values, dtype=float)
    count = len(values)
    if count == 0 or not np.isfinite(values).all():
        return float(np.median(values))
    half = count // 2
    if count % 2:
        return float(np.partition(values, half)[half])
    part = np.partition(values, (half - 1, half))
    return float((part[half - 1] + part[half]) / 2.0)


def robust_sigma(residuals: np.ndarray, parameters: int, floor: float = 0.01) -> float:
    """Noise estimate from fit residuals: normalised median absolute deviation, corrected for dof."""
    m = len(residuals)
    if m <= parameters or m == 0:
        return floor
    mad = 1.4826 * median(np.abs(residuals))
    return max(floor, mad * float(np.sqrt(m / (m - parameters))))
