"""Rigid alignment, pairwise distances and the Cramer-Rao bound of anchor-free localization.

Pure numpy. Shapes are given as (N, d) for N points in d dimensions.
"""

from __future__ import annotations

import numpy as np

from .errors import DegenerateGeometryError, EstimationError


def pairwise_distances(points: np.ndarray) -> np.ndarray:
    """Euclidean distance matrix of ``points`` (..., N, d) -> (..., N, N); NaN rows give NaN distances."""
    diff = points[..., :, None, :] - points[..., None, :, :]
    return np.sqrt(np.einsum("...ijk,...ijk->...ij", diff, diff))


def align_rigid_batch(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, reflection: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form weighted rigid alignment of many point sets (Kabsch/Umeyama without scale).

    Finds, for every batch element, the rotation (or, with ``reflection``, the orthogonal matrix) ``R`` and
    translation ``t`` minimising ``sum_i w_i |R source_i + t - target_i|^2`` (Umeyama 1991, eqs. 38-41 with
    c = 1). Rows with a NaN in source or target get weight zero.

    Args:
        source: (B, N, d) points to move.
        target: (B, N, d) or (N, d) points to move them onto.
        weights: (B, N) or (N,) non-negative weights, default all ones.
        reflection: allow improper orthogonal matrices (det -1), as needed for range-only layouts,
            which are determined only up to a mirror image.

    Returns:
        ``R`` (B, d, d) and ``t`` (B, d) with ``source @ R.T + t`` close to ``target``. Batch elements with
        fewer than two usable points get the identity and the translation of their centroids (or zero).
    """
    source = np.asarray(source, dtype=float)
    target = np.broadcast_to(np.asarray(target, dtype=float), source.shape)
    dim = source.shape[-1]
    valid = ~(np.isnan(source).any(-1) | np.isnan(target).any(-1))
    w = valid.astype(float) if weights is None else np.where(valid, weights, 0.0)
    wsum = w.sum(-1)
    safe = np.where(wsum > 0, wsum, 1.0)
    src = np.where(valid[..., None], source, 0.0)
    tgt = np.where(valid[..., None], target, 0.0)
    few = (valid.sum(-1) < 2) | (wsum <= 0)
    if dim == 2:
        return _align_rigid_2d(src, tgt, w, safe, few, reflection)
    return _align_rigid_svd(src, tgt, w, safe, few, reflection)


def _align_rigid_svd(src, tgt, w, safe, few, reflection):
    """:func:`align_rigid_batch` by the SVD of the cross-covariance, in any dimension."""
    dim = src.shape[-1]
    mu_s = np.einsum("bn,bnd->bd", w, src) / safe[:, None]
    mu_t = np.einsum("bn,bnd->bd", w, tgt) / safe[:, None]
    cov = np.einsum("bn,bni,bnj->bij", w, tgt - mu_t[:, None], src - mu_s[:, None])
    u, _, vt = np.linalg.svd(cov)
    if not reflection:
        sign = np.sign(np.linalg.det(u @ vt))
        u[..., :, -1] *= np.where(sign == 0, 1.0, sign)[:, None]
    rot = u @ vt
    rot[few] = np.eye(dim)
    trans = mu_t - np.einsum("bij,bj->bi", rot, mu_s)
    return rot, trans


_NEAR_SINGULAR = 1e-9
"""Relative determinant of the 2x2 cross-covariance below which the planar closed form defers to the SVD."""


def _align_rigid_2d(src, tgt, w, safe, few, reflection):
    """Planar case of :func:`align_rigid_batch` in closed form (no SVD).

    The orthogonal matrix maximising ``trace(R^T C)`` for the 2x2 cross-covariance ``C = [[a, b], [c, d]]``
    is the rotation with ``(cos, sin)`` along ``(a + d, c - b)`` or the reflection with ``(cos, sin)`` along
    ``(a - d, b + c)``, whichever is longer (the reflection exactly when ``det C < 0``).
    """
    sx, sy, tx, ty = src[..., 0], src[..., 1], tgt[..., 0], tgt[..., 1]
    msx = (w * sx).sum(-1) / safe
    msy = (w * sy).sum(-1) / safe
    mtx = (w * tx).sum(-1) / safe
    mty = (w * ty).sum(-1) / safe
    ux, uy = sx - msx[:, None], sy - msy[:, None]
    vx, vy = w * (tx - mtx[:, None]), w * (ty - mty[:, None])
    a = (vx * ux).sum(-1)
    b = (vx * uy).sum(-1)
    c = (vy * ux).sum(-1)
    d = (vy * uy).sum(-1)
    p_rot, q_rot = a + d, c - b
    p_ref, q_ref = a - d, b + c
    n_rot = np.hypot(p_rot, q_rot)
    n_ref = np.hypot(p_ref, q_ref)
    use_ref = (n_ref > n_rot) if reflection else np.zeros(len(a), bool)
    norm = np.where(use_ref, n_ref, n_rot)
    safe_norm = np.where(norm > 0, norm, 1.0)
    cos = np.where(few, 1.0, np.where(use_ref, p_ref, p_rot) / safe_norm)
    sin = np.where(few, 0.0, np.where(use_ref, q_ref, q_rot) / safe_norm)
    mirror = np.where(~few & use_ref, -1.0, 1.0)
    rot = np.empty((len(a), 2, 2))
    rot[:, 0, 0] = cos
    rot[:, 1, 0] = sin
    rot[:, 0, 1] = -mirror * sin
    rot[:, 1, 1] = mirror * cos
    trans = np.stack([mtx - (cos * msx + rot[:, 0, 1] * msy), mty - (sin * msx + rot[:, 1, 1] * msy)], axis=1)
    # Rank-deficient cross-covariances (e.g. two common points) leave the mirror choice to rounding:
    # these take the SVD, so they resolve exactly as the general path does.
    vague = ~few & (np.abs(a * d - b * c) <= _NEAR_SINGULAR * (a * a + b * b + c * c + d * d))
    if vague.any():
        rot[vague], trans[vague] = _align_rigid_svd(
            src[vague], tgt[vague], w[vague], safe[vague], few[vague], reflection
        )
    return rot, trans


def align_rigid(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, reflection: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid alignment of one point set: ``source @ R.T + t`` ~ ``target``; see :func:`align_rigid_batch`.

    Args:
        source, target: (N, d); rows with NaN are ignored.
        weights: (N,) or None.

    Raises:
        DegenerateGeometryError: fewer than two usable point pairs.
    """
    source = np.asarray(source, dtype=float)
    target = np.asarray(target, dtype=float)
    if source.shape != target.shape or source.ndim != 2:
        raise EstimationError(
            f"align_rigid needs two (N, d) arrays of one shape, got {source.shape} {target.shape}"
        )
    usable = ~(np.isnan(source).any(-1) | np.isnan(target).any(-1))
    if usable.sum() < 2:
        raise DegenerateGeometryError(
            f"rigid alignment needs at least 2 common points, got {int(usable.sum())}"
        )
    w = None if weights is None else np.asarray(weights, dtype=float)[None]
    rot, trans = align_rigid_batch(source[None], target[None], w, reflection)
    return rot[0], trans[0]


def apply_rigid(points: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Apply ``x -> R x + t`` to (..., N, d) points with (..., d, d) and (..., d) transforms."""
    if points.shape[-1] == 2 and rot.shape[-2:] == (2, 2):
        x, y = points[..., 0], points[..., 1]
        out = np.empty(np.broadcast_shapes(points.shape, (*rot.shape[:-2], 1, 2), (*trans.shape[:-1], 1, 2)))
        out[..., 0] = rot[..., 0, 0, None] * x + rot[..., 0, 1, None] * y + trans[..., 0, None]
        out[..., 1] = rot[..., 1, 0, None] * x + rot[..., 1, 1, None] * y + trans[..., 1, None]
        return out
    return np.einsum("...ij,...nj->...ni", rot, points) + trans[..., None, :]


def aligned_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-node error (N,) after the best rigid alignment with reflection of ``estimate`` onto ``truth``.

    NaN where either is NaN.
    """
    rot, trans = align_rigid(estimate, truth)
    moved = estimate @ rot.T + trans
    return np.linalg.norm(moved - truth, axis=-1)


def range_jacobian(positions: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances and their Jacobian for the listed pairs.

    Args:
        positions: (N, d).
        pairs: (M, 2) int indices.

    Returns:
        ``dist`` (M,) and ``J`` (M, N*d), where ``J[k, i*d + c] = d dist_k / d positions[i, c]``.
    """
    n, dim = positions.shape
    i, j = pairs[:, 0], pairs[:, 1]
    diff = positions[i] - positions[j]
    dist = np.linalg.norm(diff, axis=1)
    unit = diff / np.where(dist > 1e-12, dist, 1.0)[:, None]
    jac = np.zeros((len(pairs), n, dim))
    rows = np.arange(len(pairs))
    jac[rows, i] = unit
    jac[rows, j] = -unit
    return dist, jac.reshape(len(pairs), n * dim)


def crb_position_rmse(positions: np.ndarray, sigma: float, links: np.ndarray | None = None) -> float:
    """Cramer-Rao bound on the per-node position RMSE of anchor-free localization from ranges.

    With independent Gaussian range noise of standard deviation ``sigma`` on every measured link, the Fisher
    information is ``F = J^T J / sigma^2`` (J: Jacobian of the distances w.r.t. all coordinates). Ranges fix
    the layout only up to a rigid motion (3 gauge freedoms in 2-D, 6 in 3-D), so F is singular and the bound
    after the best rigid alignment is given by its pseudo-inverse: ``RMSE >= sqrt(trace(F^+) / N)``.

    Args:
        positions: (N, d) true positions (NaN rows are left out).
        sigma: range noise standard deviation in metres.
        links: optional (N, N) boolean matrix of measured links; default all pairs.

    Returns:
        The bound in metres.

    Raises:
        DegenerateGeometryError: fewer than 3 placed nodes, or a layout the links do not make rigid.
    """
    positions = np.asarray(positions, dtype=float)
    keep = ~np.isnan(positions).any(-1)
    pts = positions[keep]
    n, dim = pts.shape
    if n < dim + 1:
        raise DegenerateGeometryError(f"the Cramer-Rao bound needs at least {dim + 1} nodes, got {n}")
    mask = np.ones((n, n), bool) if links is None else np.asarray(links, bool)[np.ix_(keep, keep)]
    iu, ju = np.triu_indices(n, 1)
    sel = mask[iu, ju]
    pairs = np.stack([iu[sel], ju[sel]], axis=1)
    _, jac = range_jacobian(pts, pairs)
    fisher = jac.T @ jac / sigma**2
    gauge = dim * (dim + 1) // 2
    eig = np.linalg.eigvalsh(fisher)
    informative = eig[gauge:]
    if informative.size == 0 or informative[0] <= 1e-9 * max(eig[-1], 1e-300):
        raise DegenerateGeometryError("the measured links do not make this layout rigid")
    return float(np.sqrt(np.sum(1.0 / informative) / n))
