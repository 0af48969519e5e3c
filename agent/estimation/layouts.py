"""Algorithm 1 of the paper, batched: one layout per base pair, then consensus alignment.

For a base pair (n, m), node n sits at the origin and m at (d_nm, 0) and every other node i is placed by
the law of cosines::

    x_i = (d_nm^2 + d_ni^2 - d_mi^2) / (2 d_nm),    y_i = +-sqrt(d_ni^2 - x_i^2)

All N(N-1)/2 bases are computed at once as (B, N, 2) arrays. The sign of y_i is resolved against every
other node's range (not only against one reference), which keeps one bad range from flipping a point.
Layouts are then aligned to a common consensus by closed-form rigid alignment with reflection, iterated as
in generalised Procrustes analysis. This replaces the coarse search over shifts and rotations of the
paper's implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import EstimationError
from .geometry import align_rigid_batch, apply_rigid


@dataclass(frozen=True)
class Layouts:
    """Layouts of all usable bases, in each base's own frame or aligned to a consensus."""

    bases: np.ndarray
    """(B, 2) int: node indices (n, m) of each base, n < m."""
    points: np.ndarray
    """(B, N, 2) positions per layout; NaN where a node could not be placed in that layout."""

    @property
    def placed(self) -> np.ndarray:
        """(B, N) bool: node placed in layout."""
        return ~np.isnan(self.points[..., 0])


@dataclass(frozen=True)
class Alignment:
    """Layouts aligned to their consensus."""

    layouts: Layouts
    """The layouts, moved into the consensus frame."""
    consensus: np.ndarray
    """(N, 2) mean (or median) aligned position per node; NaN for a node no layout places."""
    errors: np.ndarray
    """(B,) mean squared distance of each aligned layout to the consensus over its placed nodes (m^2)."""


def candidate_bases(dist: np.ndarray, min_baseline: float) -> np.ndarray:
    """(B, 2) pairs n < m with a finite range of at least ``min_baseline`` metres."""
    n = dist.shape[0]
    iu, ju = np.triu_indices(n, 1)
    d = dist[iu, ju]
    ok = np.isfinite(d) & (d >= min_baseline)
    return np.stack([iu[ok], ju[ok]], axis=1)


def best_bases(dist: np.ndarray, bases: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` bases with the best conditioning (long baseline, well-spread third nodes).

    The score is the baseline length times the number of nodes both base nodes range to: short baselines
    amplify range noise into position noise, and missing ranges leave nodes unplaced.
    """
    if len(bases) <= count:
        return bases
    n_idx, m_idx = bases[:, 0], bases[:, 1]
    known = np.isfinite(dist)
    shared = (known[n_idx] & known[m_idx]).sum(1)
    score = dist[n_idx, m_idx] * shared
    order = np.argsort(-score, kind="stable")[:count]
    return bases[np.sort(order)]


def build_layouts(
    dist: np.ndarray,
    *,
    min_baseline: float = 0.5,
    min_height: float = 0.2,
    max_bases: int | None = None,
    sign_sweeps: int = 2,
) -> Layouts:
    """Triangulate every node in every base's frame (Algorithm 1 of the paper, batched).

    Args:
        dist: (N, N) symmetric distance matrix, NaN for missing ranges.
        min_baseline: bases shorter than this (metres) are skipped: they amplify range noise.
        min_height: a base is skipped when no third node lies at least this far (metres) from the base line:
            the layout would be nearly one-dimensional and its mirror sign undefined.
        max_bases: keep only this many best-conditioned bases (all when None).
        sign_sweeps: passes of sign refinement against all other nodes' ranges.

    Returns:
        The layouts of all usable bases (possibly none).
    """
    dist = np.asarray(dist, dtype=float)
    if dist.ndim != 2 or dist.shape[0] != dist.shape[1]:
        raise EstimationError(f"distance matrix must be square, got shape {dist.shape}")
    n = dist.shape[0]
    bases = candidate_bases(dist, min_baseline)
    if max_bases is not None:
        bases = best_bases(dist, bases, max_bases)
    if n < 3 or len(bases) == 0:
        return Layouts(bases.reshape(-1, 2), np.full((len(bases), n, 2), np.nan))
    b_n, b_m = bases[:, 0], bases[:, 1]
    d_nm = dist[b_n, b_m][:, None]
    d_ni = dist[b_n]
    d_mi = dist[b_m]
    x = (d_nm**2 + d_ni**2 - d_mi**2) / (2.0 * d_nm)
    y_abs = np.sqrt(np.clip(d_ni**2 - x**2, 0.0, None))
    rows = np.arange(len(bases))
    x[rows, b_n] = 0.0
    x[rows, b_m] = d_nm[:, 0]
    y_abs[rows, b_n] = 0.0
    y_abs[rows, b_m] = 0.0

    # Mirror gauge: the node farthest from the base line gets y > 0.
    height = np.where(np.isnan(y_abs), -1.0, y_abs)
    ref = np.argmax(height, axis=1)
    usable = height[rows, ref] >= min_height
    # Layouts without a usable third node are dropped below, so their signs are never resolved.
    bases, x, y_abs, ref = bases[usable], x[usable], y_abs[usable], ref[usable]
    rows = np.arange(len(bases))
    x_r, y_r = x[rows, ref][:, None], y_abs[rows, ref][:, None]
    d_ir = dist[ref]
    dx_r = (x - x_r) ** 2
    cost_pos = (np.sqrt(dx_r + (y_abs - y_r) ** 2) - d_ir) ** 2
    cost_neg = (np.sqrt(dx_r + (y_abs + y_r) ** 2) - d_ir) ** 2
    sign = np.where(cost_neg < cost_pos, -1.0, 1.0)
    sign[rows, ref] = 1.0
    sign = _refine_signs(dist, x, y_abs, sign, ref, sign_sweeps)
    points = np.stack([x, sign * y_abs], axis=-1)
    return Layouts(bases, points)


_SWEEP_CHUNK_ELEMENTS = 1 << 17
"""Layouts per block of the sign sweep are chosen so one (b, N, N) temporary holds about this many values."""


def _refine_signs(dist, x, y_abs, sign, ref, sweeps):
    """Jacobi sweeps of the mirror signs (B, N) against the ranges to every other placed node.

    Each node's sign is set to the one whose ranges to all other nodes (at their current signs) fit best.
    A layout whose signs did not change in a sweep would give the same signs again, so later sweeps only
    revisit the layouts that changed. Missing ranges, unplaced nodes and the diagonal are left out.
    """
    n = dist.shape[0]
    target = np.where(np.eye(n, dtype=bool), np.nan, dist)
    todo = np.arange(len(x))
    chunk = max(1, _SWEEP_CHUNK_ELEMENTS // max(n * n, 1))
    for _ in range(sweeps):
        if len(todo) == 0:
            break
        changed = np.zeros(len(todo), bool)
        for start in range(0, len(todo), chunk):
            sel = todo[start : start + chunk]
            xs, ya = x[sel], y_abs[sel]
            y = sign[sel] * ya
            dx2 = xs[:, :, None] - xs[:, None, :]
            np.multiply(dx2, dx2, out=dx2)
            c_pos = _sign_cost(dx2, ya[:, :, None] - y[:, None, :], target)
            c_neg = _sign_cost(dx2, ya[:, :, None] + y[:, None, :], target)
            new = np.where(c_neg < c_pos, -1.0, 1.0)
            new[np.arange(len(sel)), ref[sel]] = 1.0
            changed[start : start + chunk] = (new != sign[sel]).any(1)
            sign[sel] = new
        todo = todo[changed]
    return sign


def _sign_cost(dx2, dy, target):
    """(b, N) sum over j of (|(dx, dy)_ij| - target_ij)^2, leaving out NaN terms; ``dy`` is overwritten."""
    np.multiply(dy, dy, out=dy)
    dy += dx2
    np.sqrt(dy, out=dy)
    dy -= target
    np.multiply(dy, dy, out=dy)
    np.fmax(dy, 0.0, out=dy)  # NaN (missing range, unplaced node, diagonal) -> 0
    return dy.sum(axis=2)


def align_layouts(layouts: Layouts, *, iterations: int = 4, robust: bool = False) -> Alignment:
    """Align all layouts to a common consensus (generalised Procrustes with reflection).

    The consensus starts as the layout that places the most nodes and is then re-estimated as the mean
    (``robust=False``, the paper's average positions) or the per-coordinate median (``robust=True``, which
    a faulty node's layouts cannot drag) of the aligned layouts.

    Returns:
        The aligned layouts, the consensus (N, 2) and the per-layout errors (B,).
    """
    pts = layouts.points
    b, n, _ = pts.shape
    if b == 0:
        return Alignment(layouts, np.full((n, 2), np.nan), np.zeros(0))
    placed = layouts.placed
    spread = np.nanmax(np.abs(pts[..., 1]), axis=1)
    first = int(np.lexsort((-np.nan_to_num(spread), -placed.sum(1)))[0])
    consensus = pts[first].copy()
    aligned = pts
    for _ in range(iterations):
        rot, trans = align_rigid_batch(pts, consensus)
        aligned = apply_rigid(pts, rot, trans)
        new = _nanmedian(aligned) if robust else _nanmean(aligned)
        # Nodes the first layout missed enter the consensus as soon as another layout places them.
        consensus = np.where(np.isnan(new), consensus, new)
    sq = np.sum((aligned - consensus) ** 2, axis=-1)
    counts = np.maximum(placed.sum(1), 1)
    errors = np.where(placed, sq, 0.0).sum(1) / counts
    return Alignment(Layouts(layouts.bases, aligned), consensus, errors)


def _nanmean(values: np.ndarray) -> np.ndarray:
    """Mean over axis 0 ignoring NaN, NaN where every value is NaN (without a RuntimeWarning)."""
    ok = ~np.isnan(values)
    count = ok.sum(0)
    total = np.where(ok, values, 0.0).sum(0)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _nanmedian(values: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN, NaN where every value is NaN (without a RuntimeWarning)."""
    ordered = np.sort(values, axis=0)  # NaN sorts last
    count = (~np.isnan(ordered)).sum(0)
    lo = np.take_along_axis(ordered, np.maximum(count - 1, 0)[None] // 2, axis=0)[0]
    hi = np.take_along_axis(ordered, count[None] // 2 - (count[None] == 0), axis=0)[0]
    return np.where(count > 0, (lo + hi) / 2.0, np.nan)
