"""Nonlinear least squares over ranges: positions, a common range offset and per-node biases.

The measurement model for a link (i, j) is::

    d_ij = |x_i - x_j| + c + b_i + b_j + noise

with ``c`` the common offset (uncalibrated antenna delay; optional) and ``b_k`` a per-node bias, used only for
the nodes listed in ``bias_nodes`` (fault repair and likelihood-ratio tests). Two solvers share one model and
one analytic Jacobian: a damped Gauss-Newton with iteratively reweighted robust losses in plain numpy (fast,
the default), and :func:`scipy.optimize.least_squares` (reference, and for users who want its options).
Ranges fix the layout only up to a rigid motion; the damping keeps those gauge directions at the start value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, unique
from functools import cached_property, lru_cache

import numpy as np
from numpy.linalg import LinAlgError
from scipy.linalg import lapack

from .errors import EstimationError
from .geometry import range_jacobian

try:  # numpy.einsum is this call when not asked to optimise (as everywhere here), after its dispatch
    from numpy._core.multiarray import c_einsum as einsum
except ImportError:  # pragma: no cover
    einsum = np.einsum
try:  # numpy.linalg.solve's kernel
    from numpy.linalg import _umath_linalg
except ImportError:  # pragma: no cover
    _umath_linalg = None


@unique
class Loss(Enum):
    """Loss applied to range residuals in units of the scale (``k`` times sigma)."""

    LINEAR = "linear"
    HUBER = "huber"
    CAUCHY = "cauchy"


@unique
class Solver(Enum):
    """Which implementation solves the least-squares problem."""

    NUMPY = "numpy"
    SCIPY = "scipy"


@dataclass(frozen=True)
class Fit:
    """Result of a least-squares fit."""

    positions: np.ndarray
    """(N, 2) fitted positions; NaN for nodes outside the fit."""
    offset: float
    """Common range offset in metres (0 when not estimated and not given)."""
    biases: dict[int, float]
    """Fitted bias per node index listed in ``bias_nodes``, in metres."""
    pairs: np.ndarray
    """(M, 2) node indices of the links used."""
    residuals: np.ndarray
    """(M,) measured minus modelled range, in metres."""
    weights: np.ndarray
    """(M,) final robust weights (1 for the linear loss)."""
    iterations: int
    """Solver iterations used."""

    @cached_property
    def fitted(self) -> tuple[int, ...]:
        """Indices of the nodes the fit placed (computed once: a fit's positions are not changed)."""
        return tuple(np.flatnonzero(np.isfinite(self.positions).all(1)).tolist())

    @cached_property
    def rss(self) -> float:
        """Plain sum of squared residuals (computed once: a fit's residuals are not changed)."""
        return float((self.residuals**2).sum())


@lru_cache(maxsize=64)
def upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices i < j of an n x n matrix, read-only and shared between calls."""
    iu, ju = np.triu_indices(n, 1)
    iu.setflags(write=False)
    ju.setflags(write=False)
    return iu, ju


_LARGEST = float(np.finfo(float).max)


def finite_values(values: np.ndarray) -> np.ndarray:
    """:func:`numpy.nan_to_num` of a float64 array, bit for bit (NaN to 0, infinities to the largest finite
    values of their sign), without its overhead."""
    return np.where(np.isnan(values), 0.0, np.minimum(np.maximum(values, -_LARGEST), _LARGEST))


def _raise_singular(error: str, flag: int) -> None:
    raise LinAlgError("Singular matrix")


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`numpy.linalg.solve` of float64 stacks ``a`` (..., M, M) and ``b`` (..., M, K), bit for bit: the
    same LAPACK routine, raising :class:`numpy.linalg.LinAlgError` on a singular matrix, without the argument
    checks and conversions of the public function (a frame solves many small systems)."""
    if _umath_linalg is None:  # pragma: no cover
        return np.linalg.solve(a, b)
    with np.errstate(call=_raise_singular, invalid="call", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.solve(a, b, signature="dd->d")


@lru_cache(maxsize=64)
def _upper_pair_rows(n: int) -> np.ndarray:
    """(n (n - 1) / 2, 2) the pairs i < j of :func:`upper_pairs` as rows, read-only and shared."""
    iu, ju = upper_pairs(n)
    rows = np.stack([iu, ju], axis=1)
    rows.setflags(write=False)
    return rows


def links_of(dist: np.ndarray, nodes: np.ndarray | None = None, drop: set[tuple[int, int]] | None = None):
    """(M, 2) pairs i < j with a finite range, both ends in ``nodes`` (all when None), minus ``drop``."""
    n = dist.shape[0]
    iu, ju = upper_pairs(n)
    ok = np.isfinite(dist[iu, ju])
    if nodes is not None:
        member = np.zeros(n, bool)
        member[nodes] = True
        ok &= member[iu] & member[ju]
    if drop:
        dropped = np.array([(int(a), int(b)) for a, b in drop], dtype=np.int64).reshape(-1, 2)
        inside = ((dropped >= 0) & (dropped < n)).all(1)
        codes = dropped[inside, 0] * n + dropped[inside, 1]
        ok &= ~np.isin(iu * n + ju, codes)
    return _upper_pair_rows(n)[ok]


def robust_weights(z: np.ndarray, loss: Loss) -> np.ndarray:
    """IRLS weights for standardised residuals ``z`` (residual / scale)."""
    if loss is Loss.LINEAR:
        return np.ones_like(z)
    az = np.abs(z)
    if loss is Loss.HUBER:
        return np.where(az <= 1.0, 1.0, 1.0 / np.maximum(az, 1e-12))
    return 1.0 / (1.0 + z**2)


def _extra_columns(pairs, n_bias, bias_index, with_offset):
    """(M, k) Jacobian columns of the offset and bias parameters (constant in the positions)."""
    cols = []
    if with_offset:
        cols.append(np.ones((len(pairs), 1)))
    if n_bias:
        block = np.zeros((len(pairs), n_bias))
        rows = np.arange(len(pairs))
        for side in (0, 1):
            k = bias_index[pairs[:, side]]
            has = k >= 0
            block[rows[has], k[has]] += 1.0
        cols.append(block)
    return np.hstack(cols) if cols else np.zeros((len(pairs), 0))


def _unit_vectors(pos, pairs):
    """Lengths (M,) and unit vectors (M, 2) from ``pos[j]`` to ``pos[i]`` for the (M, 2) ``pairs`` (i, j)."""
    diff = pos.take(pairs[:, 0], axis=0)
    diff -= pos.take(pairs[:, 1], axis=0)
    dist = np.sqrt(einsum("ij,ij->i", diff, diff))
    diff /= np.where(dist > 1e-12, dist, 1.0)[:, None]
    return dist, diff


_DENSE_MAX_SIZE = 48
"""Normal matrices up to this size are assembled from a dense Jacobian (one matrix product); larger ones
by scattering the 2x2 blocks of each link (cost linear in the number of links)."""


class LinkSums:
    """Normal equations assembled by summing, for every node, the terms of its links in scatter order.

    Scattering the terms of each link into a normal system (``np.bincount`` over each term's flat index)
    adds, for node ``a``, first the terms of the links ``(a, j)`` in link order, then those of the links
    ``(i, a)``, each to a bin that starts at zero; a link's off-diagonal 2x2 blocks receive one term each.
    Here the terms are gathered into a table of ``width`` (the largest node degree) rows by node and summed
    row by row from zero: the additions are the scatter's own, in its order, so the sums agree with it bit
    for bit (signed zeros too), at a fraction of the cost (no index arrays over every value, no bins over
    the whole matrix). The layout follows :class:`NormalAssembler`: unknowns ``2 a`` and ``2 a + 1`` are
    the coordinates of node ``a``, the ``k`` extra columns (offset, biases) follow the ``2 n_nodes``
    coordinates.
    """

    def __init__(self, pairs: np.ndarray, n_nodes: int, extras: int) -> None:
        """Args:
        pairs: (M, 2) local node indices i < j of the links.
        n_nodes: nodes of the system (``pairs`` index into ``range(n_nodes)``).
        extras: extra columns after the node coordinates.
        """
        m = len(pairs)
        self.m = m
        self.n2 = 2 * n_nodes
        self.extras = extras
        self.size = size = self.n2 + extras
        keys = np.concatenate([pairs[:, 0], pairs[:, 1]])
        order = np.argsort(keys, kind="stable")  # by node; the (a, j) links first, each side in link order
        counts = np.bincount(keys, minlength=n_nodes)
        first = np.cumsum(counts) - counts
        ranked = keys[order]
        table = np.full((int(counts.max(initial=0)), n_nodes), 2 * m)  # padding: the zero row 2 M
        table[np.arange(2 * m) - first[ranked], ranked] = order
        self.table = table
        """(width, n_nodes): row of each node's k-th term in a (2 M + 1, features) term array."""
        r_idx = np.array([0, 0, 1, 1])
        c_idx = np.array([0, 1, 0, 1])
        i2, j2 = 2 * pairs[:, :1], 2 * pairs[:, 1:]
        a2 = 2 * np.arange(n_nodes)[:, None]
        rows = (a2[:, :, None] + np.arange(2)[:, None]).reshape(n_nodes, 2, 1)  # (a, r, 1)
        cols = (self.n2 + np.arange(extras))[None, None, :]  # (1, 1, e)
        self._index = np.concatenate(
            [
                ((a2 + r_idx) * size + a2 + c_idx).ravel(),  # each node's diagonal 2x2 block
                ((i2 + r_idx) * size + j2 + c_idx).ravel(),  # each link's (i, j) block
                ((j2 + r_idx) * size + i2 + c_idx).ravel(),  # and its (j, i) block
                (rows * size + cols).ravel(),  # the node-by-extra block, entry (a, r k + e)
                (cols * size + rows).ravel(),  # and the extra-by-node block
            ]
        )
        """Flat indices into ``normal`` of the values :meth:`assemble` lays out."""
        self._batch_index = self._index
        """:attr:`_index` for the most systems stacked so far (a prefix serves fewer)."""

    def _flat_index(self, count: int) -> np.ndarray:
        """:attr:`_index` for ``count`` stacked systems."""
        per = len(self._index)
        if len(self._batch_index) < count * per:
            steps = np.arange(count)[:, None] * (self.size * self.size)
            self._batch_index = (self._index + steps).ravel()
        return self._batch_index[: count * per]

    def assemble(self, weights, unit, resid, extra, normal, grad) -> np.ndarray | None:
        """Fill the node rows and columns of ``normal`` (*L, size, size) and the node part of ``grad``
        (*L, size), both zeroed and contiguous, for a leading batch shape ``L``.

        Args:
            weights: (*L, M) link weights.
            unit: (*L, M, 2) unit vectors of the links.
            resid: (*L, M) residuals.
            extra: (*L, M, k) offset and bias columns of the Jacobian (k = ``extras``).
            normal, grad: filled in place.

        Returns:
            ``weights[..., None] * extra`` (*L, M, k), for the extra-by-extra block and the extra part of
            ``grad`` (None when ``extras`` is 0).
        """
        m, k = self.m, self.extras
        lead = weights.shape[:-1]
        ux, uy = unit[..., 0], unit[..., 1]
        # (2 M + 1, features): the terms of each link on its first node, on its second node, then zeros
        terms = np.empty((*lead, 2 * m + 1, 6 + 2 * k))
        terms[..., -1, :] = 0.0
        mine, theirs = terms[..., :m, :], terms[..., m : 2 * m, :]
        wx, wy = weights * ux, weights * uy  # w u u^T entry by entry, as (w u_r) u_c
        np.multiply(wx, ux, out=mine[..., 0])
        np.multiply(wx, uy, out=mine[..., 1])
        np.multiply(wy, ux, out=mine[..., 2])
        np.multiply(wy, uy, out=mine[..., 3])
        theirs[..., :4] = mine[..., :4]
        wr = weights * resid
        np.multiply(wr, ux, out=mine[..., 4])
        np.multiply(wr, uy, out=mine[..., 5])
        we = None
        if k:
            we = weights[..., None] * extra
            np.multiply(we, ux[..., None], out=mine[..., 6 : 6 + k])
            np.multiply(we, uy[..., None], out=mine[..., 6 + k :])
        np.negative(mine[..., 4:], out=theirs[..., 4:])
        # a reduction over an axis that is not the innermost one adds row by row, from the initial zero
        sums = np.add.reduce(terms.take(self.table, axis=-2), axis=-3, initial=0.0)  # (*L, N, features)
        # a scatter adds each off-diagonal term to a zero bin: 0 - x is that sum for every x, signed zeros too
        off = 0.0 - mine[..., :4]
        parts = [sums[..., :4], off, off]
        if k:
            parts += [sums[..., 6:], sums[..., 6:]]
        values = np.concatenate([part.reshape(*lead, -1) for part in parts], axis=-1)
        count = math.prod(lead)
        normal.reshape(-1)[self._flat_index(count)] = values.reshape(-1)
        grad[..., : self.n2] = sums[..., 4:6].reshape(*lead, self.n2)
        return we


def link_sums(pairs: np.ndarray, n_nodes: int, extras: int) -> LinkSums:
    """The :class:`LinkSums` of a link set, shared between the fits of a frame that use the same links
    (the fault-free fit, the hypothesis batches, the bias test and the final refinement)."""
    key = np.ascontiguousarray(pairs, dtype=np.int64)
    return _cached_link_sums(key.tobytes(), key.shape, n_nodes, extras)


@lru_cache(maxsize=16)
def _cached_link_sums(key: bytes, shape: tuple[int, ...], n_nodes: int, extras: int) -> LinkSums:
    return LinkSums(np.frombuffer(key, dtype=np.int64).reshape(shape), n_nodes, extras)


class NormalAssembler:
    """Assembles ``J^T W J`` and ``J^T W r`` link by link.

    Each link touches two nodes: its block of ``J^T W J`` is ``+w u u^T`` on both diagonal blocks and
    ``-w u u^T`` off the diagonal. The layout of the sums depends only on the links, so it is computed once
    per fit (:class:`LinkSums`); ``extra`` (M, k) holds the offset and bias columns. Small systems are
    assembled from a dense Jacobian whose constant columns are filled once; large ones never form the
    Jacobian.
    """

    def __init__(self, n_nodes: int, pairs: np.ndarray, extra: np.ndarray) -> None:
        self.n2 = 2 * n_nodes
        self.extra = extra
        self.size = self.n2 + extra.shape[1]
        m = len(pairs)
        size = self.size
        self.dense = size <= _DENSE_MAX_SIZE
        if self.dense:
            self.jac = np.zeros((m, size))
            self.jac[:, self.n2 :] = extra
            self.jac_index = _jacobian_index(np.ascontiguousarray(pairs, dtype=np.int64).tobytes(), size)
            return
        self.link_sums = link_sums(pairs, n_nodes, extra.shape[1])

    def __call__(self, unit: np.ndarray, weights: np.ndarray | None, resid: np.ndarray):
        """``J^T W J`` and ``J^T W r``; ``weights`` None: every link of weight 1."""
        if self.dense:
            jac = self.jac
            ux, uy = unit[:, 0], unit[:, 1]
            jac.reshape(-1)[self.jac_index] = np.concatenate([ux, uy, -ux, -uy])  # (jac is contiguous)
            weighted = jac.T if weights is None else jac.T * weights
            return weighted @ jac, weighted @ resid
        if weights is None:
            weights = np.ones(len(resid))
        n2, size, extra = self.n2, self.size, self.extra
        normal = np.zeros((size, size))
        grad = np.zeros(size)
        we = self.link_sums.assemble(weights, unit, resid, extra, normal, grad)
        if we is not None:
            normal[n2:, n2:] = we.T @ extra
            grad[n2:] = we.T @ resid
        return normal, grad


@lru_cache(maxsize=16)
def _jacobian_index(pairs: bytes, size: int) -> np.ndarray:
    """Flat indices into a dense (M, size) Jacobian of each link's x and y entries at its first node, then at
    its second, for the (M, 2) int64 ``pairs`` (read-only; the links of a frame's fits are the same)."""
    links = np.frombuffer(pairs, dtype=np.int64).reshape(-1, 2)
    rows = np.arange(len(links)) * size
    i2, j2 = 2 * links[:, 0], 2 * links[:, 1]
    index = np.concatenate([rows + i2, rows + i2 + 1, rows + j2, rows + j2 + 1])
    index.setflags(write=False)
    return index


def normal_equations(pos, pairs, unit, extra, weights, resid):
    """``J^T W J`` and ``J^T W r`` for one linearisation point (see :class:`NormalAssembler`)."""
    return NormalAssembler(len(pos), pairs, extra)(unit, weights, resid)


def fit(
    dist: np.ndarray,
    init: np.ndarray,
    *,
    nodes: np.ndarray | None = None,
    scale: float = 0.1,
    loss: Loss = Loss.LINEAR,
    offset: float | None = 0.0,
    bias_nodes: tuple[int, ...] = (),
    drop: set[tuple[int, int]] | None = None,
    bias_init: tuple[float, ...] | None = None,
    max_iterations: int = 30,
    tolerance: float = 1e-4,
    solver: Solver = Solver.NUMPY,
) -> Fit:
    """Fit positions (and optionally a common offset and per-node biases) to measured ranges.

    Args:
        dist: (N, N) measured ranges, NaN where missing.
        init: (N, 2) starting positions (finite for every node in ``nodes``).
        nodes: indices of the nodes to fit (default all); other nodes and their links are ignored.
        scale: residual scale of the robust loss in metres (typically 1.5-3 sigma).
        loss: robust loss.
        offset: a known common range offset (subtracted), or None to estimate it.
        bias_nodes: node indices that get a free range bias each.
        drop: links (i, j), i < j, to leave out.
        bias_init: start values of the biases of ``bias_nodes`` (default zeros).
        max_iterations, tolerance: stopping rule on the step norm (metres).
        solver: numpy Gauss-Newton/IRLS or scipy.optimize.least_squares (trust region reflective).

    Raises:
        EstimationError: a fitted node has a non-finite start position.
    """
    n = dist.shape[0]
    nodes = np.arange(n) if nodes is None else np.asarray(nodes, int)
    pairs = links_of(dist, nodes, drop)
    x0 = np.asarray(init, dtype=float)[nodes]
    if not np.isfinite(x0).all():
        raise EstimationError("every fitted node needs a finite start position")
    local = np.full(n, -1)
    local[nodes] = np.arange(len(nodes))
    lp = local[pairs]
    bias_index = np.full(len(nodes), -1)
    for k, node in enumerate(bias_nodes):
        bias_index[local[node]] = k
    estimate_offset = offset is None
    fixed_offset = 0.0 if offset is None else float(offset)
    measured = dist[pairs[:, 0], pairs[:, 1]] - fixed_offset
    n_extra = int(estimate_offset) + len(bias_nodes)
    theta = np.concatenate([x0.ravel(), np.zeros(n_extra)])
    if bias_init is not None:
        theta[x0.size + int(estimate_offset) :] = bias_init
    n_pos = x0.size

    extra = _extra_columns(lp, len(bias_nodes), bias_index, estimate_offset)

    m = len(lp)
    pair_ends = np.concatenate([lp[:, 0], lp[:, 1]])
    has_extra = extra.shape[1] > 0
    offset_only = estimate_offset and not bias_nodes  # the one extra column is all ones

    def predict(params):
        pos = params[:n_pos].reshape(-1, 2)
        ends = pos.take(pair_ends, axis=0)
        diff = ends[:m] - ends[m:]
        d = np.sqrt(einsum("ij,ij->i", diff, diff))
        diff /= np.where(d > 1e-12, d, 1.0)[:, None]
        if offset_only:
            return d + params[n_pos], pos, diff
        return (d + extra @ params[n_pos:] if has_extra else d), pos, diff

    iterations = 0
    if solver is Solver.SCIPY:
        from scipy.optimize import least_squares  # (imported when asked for: it is slow to import)

        def jacobian(params):
            return np.hstack([range_jacobian(params[:n_pos].reshape(-1, 2), lp)[1], extra])

        result = least_squares(
            lambda p: predict(p)[0] - measured,
            theta,
            jac=jacobian,
            loss=loss.value,
            f_scale=scale,
            xtol=1e-10,
            method="trf",
        )
        theta = result.x
        iterations = int(result.nfev)
        pred = predict(theta)[0]
        weights = robust_weights((measured - pred) / scale, loss)
        resid = measured - pred
    else:
        theta, weights, iterations, resid = _gauss_newton(
            predict,
            NormalAssembler(len(nodes), lp, extra),
            theta,
            measured,
            scale,
            loss,
            max_iterations,
            tolerance,
        )
    positions = np.full((n, 2), np.nan)
    positions[nodes] = theta[:n_pos].reshape(-1, 2)
    params = theta[n_pos:]
    fitted_offset = fixed_offset + (float(params[0]) if estimate_offset else 0.0)
    biases = {int(node): float(params[int(estimate_offset) + k]) for k, node in enumerate(bias_nodes)}
    return Fit(positions, fitted_offset, biases, pairs, resid, weights, iterations)


def _robust_cost(z, loss):
    """The robust cost of standardised residuals ``z`` (residual / scale)."""
    if loss is Loss.LINEAR:
        return float(np.dot(z, z))
    if loss is Loss.HUBER:
        az = np.abs(z)
        return float(np.where(az <= 1, z * z, 2 * az - 1).sum())
    return float(np.log1p(z * z).sum())


def _solve_normal(normal: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """Solve the regularised (symmetric positive definite) normal equations: Cholesky, LU as fallback."""
    chol, info = lapack.dpotrf(normal, lower=False, clean=False, overwrite_a=False)
    if info == 0:
        step, info = lapack.dpotrs(chol, grad, lower=False, overwrite_b=False)
        if info == 0:
            return step
    return np.linalg.solve(normal, grad)


def _gauss_newton(predict, assemble, theta, measured, scale, loss, max_iterations, tolerance):
    """Damped Gauss-Newton with IRLS weights and step halving on the robust cost.

    Returns the parameters, the final weights, the iterations used and the residuals at the parameters.
    """
    pred, _, unit = predict(theta)
    resid = measured - pred
    z = resid / scale
    current = _robust_cost(z, loss)
    weights = robust_weights(z, loss)
    linear = loss is Loss.LINEAR  # unit weights throughout
    size = len(theta)
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007
        normal, grad = assemble(unit, None if linear else weights, resid)
        normal.reshape(-1)[:: size + 1] += 1e-9 * normal.trace() / size + 1e-12  # (a new contiguous array)
        step = _solve_normal(normal, grad)
        for _ in range(6):
            trial = theta + step
            pred_t, _, unit_t = predict(trial)
            resid_t = measured - pred_t
            z = resid_t / scale
            c = _robust_cost(z, loss)
            if c <= current * (1 + 1e-12):
                break
            step = step * 0.5
        else:
            break
        theta, unit, resid, current = trial, unit_t, resid_t, c
        if not linear:
            weights = robust_weights(z, loss)
        if np.abs(step).max() < tolerance:
            break
    return theta, weights, it, resid


def fault_observability(positions: np.ndarray, ranges: np.ndarray, sigma: float) -> float:
    """Residual, in sigma, that a fault-free least-squares fit leaves on a range matrix.

    Used on the noise-free biased ranges of a fault frame: near 0 when some fault-free geometry explains
    them (the fault cannot be seen from ranges alone), large when it cannot.

    Args:
        positions: (N, 2) starting positions (the truth).
        ranges: (N, N) ranges to explain.
        sigma: range noise in metres.

    Returns:
        ``|r| / sigma``, the L2 norm of the residual vector over sigma.
    """
    result = fit(ranges, positions, loss=Loss.LINEAR, offset=0.0, max_iterations=50, tolerance=1e-10)
    return float(np.sqrt(result.rss) / sigma)
