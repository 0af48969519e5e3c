"""Fault hypotheses of one frame tested side by side: one batched computation for K alternatives.

The per-frame test asks, for each of the highest-ranked candidate nodes, how much of the residual a range
bias of that node alone explains, and then whether dropping a few links explains it as well. Each
hypothesis is a small problem of its own — place the candidate against the others with a free bias and
refit everything with that bias, or refit without some links — and all K problems have the same shape, so
they are solved together: every Gauss-Newton iteration is a handful of array operations over a leading
batch axis instead of K passes through Python. The arithmetic is that of the one-fit code
(:func:`agent.estimation.refine.fit` with the linear loss), so the results agree with it to rounding."""

from __future__ import annotations

import numpy as np

from .refine import _DENSE_MAX_SIZE, Fit, einsum, finite_values, link_sums, links_of, solve

BIAS_GRID_M = np.linspace(-3.0, 3.0, 31)
"""Range biases tried when placing one node with a bias of its own (metres)."""
MAX_PLACEMENT_STEP_M = 1.0
"""Longest Gauss-Newton step when placing one node with a bias (metres)."""
PLACEMENT_ITERATIONS = 20
"""Gauss-Newton iterations at most when placing one node with a bias."""
_GRID_COLUMN = BIAS_GRID_M[:, None]
_DIAGONAL_3X4 = slice(0, 11, 5)
"""Flat indices 0, 5 and 10: the diagonal of the 3 x 3 normal matrix in a row-major (3, 4) augmented
system."""
MAX_BATCH_PARAMETERS = 72
"""Largest parameter count (2 per node, plus offset and bias) solved as one dense batch; larger frames are
tested one hypothesis at a time, where the sparse normal-equation assembly of :func:`fit` is cheaper."""


def place_with_bias(
    dist: np.ndarray, positions: np.ndarray, nodes, offset: float, guesses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Place each of ``nodes`` against fixed positions of the others, with a free range bias of its own.

    The cost has local minima (a node can trade its bias for a position farther out), so every bias on
    :data:`BIAS_GRID_M` is tried with a closed-form linear trilateration (differenced against the node's
    first anchor), and the best is refined by Gauss-Newton over position and bias, from there and from the
    node's guess; the lower cost wins.

    Args:
        dist: (N, N) measured ranges, NaN where missing.
        positions: (N, 2) positions of the anchors; NaN for nodes not placed.
        nodes: (K,) node indices to place (each is left out of its own anchors).
        offset: common range offset subtracted from every range.
        guesses: (K, 2) starting guesses (NaN rows: no second start).

    Returns:
        ``(placed, bias)``: (K, 2) positions and (K,) biases in metres; a node with fewer than 3 anchors
        keeps its guess and gets a NaN bias.
    """
    nodes = np.asarray(nodes, dtype=int).reshape(-1)
    guesses = np.asarray(guesses, dtype=float).reshape(-1, 2)
    k_count = len(nodes)
    placed = guesses.copy()
    bias = np.full(k_count, np.nan)
    if k_count == 0:
        return placed, bias
    anchors_ok = np.isfinite(positions).all(1)
    rows = dist[nodes] - offset  # (K, N)
    mask = anchors_ok & np.isfinite(rows)
    mask[np.arange(k_count), nodes] = False
    enough = np.count_nonzero(mask, axis=1) >= 3
    if not enough.all():
        if not enough.any():
            return placed, bias
        sel = np.nonzero(enough)[0]
        mask, rows, starts_guess = mask[sel], rows[sel], guesses[sel]
    else:
        sel, starts_guess = slice(None), guesses
    s_count = len(mask)
    each = np.arange(s_count)
    rows = np.where(mask, rows, 0.0)
    anchors = np.where(anchors_ok[:, None], positions, 0.0)  # (N, 2)
    w = mask.astype(float)
    # Linear trilateration for every bias at once: |x - a_i|^2 = r_i^2, differenced against anchor 0.
    first = np.argmax(mask, axis=1)  # (S,) each node's first anchor
    shifted = rows[:, None, :] - _GRID_COLUMN  # (S, G, N) ranges less each grid bias
    radii2 = np.maximum(shifted, 0.0) ** 2
    wd = w.copy()
    wd[each, first] = 0.0
    squares = einsum("ni,ni->n", anchors, anchors)
    lhs = 2.0 * (anchors - anchors[first][:, None, :])  # (S, N, 2)
    rhs = (radii2[each, :, first][..., None] - radii2) + (squares - squares[first][:, None])[:, None, :]
    weighted = lhs * wd[..., None]
    cand = _least_squares_2d(np.matmul(weighted.transpose(0, 2, 1), lhs), np.matmul(rhs, weighted))
    diff = cand[:, :, None, :] - anchors  # (S, G, N, 2)
    resid = shifted - np.sqrt(einsum("sgni,sgni->sgn", diff, diff))
    best = np.argmin((w[:, None, :] * resid**2).sum(axis=2), axis=1)  # (S,)
    grid_pos, grid_bias = cand[each, best], BIAS_GRID_M[best]

    # Gauss-Newton over (x, y, bias) from two starts per node: the grid's best and the guess.
    x = np.zeros((s_count, 2, 3))
    x[:, 0, :2] = grid_pos
    x[:, 0, 2] = grid_bias
    live = np.ones((s_count, 2), bool)
    live[:, 1] = np.isfinite(starts_guess).all(1)
    x[:, 1, :2] = np.where(live[:, 1:], starts_guess, 0.0)
    x = x.reshape(-1, 3)  # (B, 3), B = 2 S
    wb = np.repeat(w, 2, axis=0)[..., None]  # (B, N, 1)
    rb = np.repeat(rows, 2, axis=0)  # (B, N)
    moving = live.reshape(-1).copy()
    # Augmented Jacobian [d/dx, d/dy, d/dbias, residual]: one product gives J^T W J and J^T W r. Every
    # start is computed on every iteration (the batch is small); only those still moving take their step.
    aug = np.ones((len(x), rows.shape[1], 4))
    for _ in range(PLACEMENT_ITERATIONS):
        if not moving.any():
            break
        diff = x[:, None, :2] - anchors  # (B, N, 2)
        d = np.sqrt(einsum("bni,bni->bn", diff, diff))
        np.divide(diff, np.maximum(d, 1e-9)[..., None], out=aug[..., :2])
        aug[..., 3] = rb - d - x[:, 2:3]
        product = np.matmul((aug[..., :3] * wb).transpose(0, 2, 1), aug)  # (B, 3, 4)
        flat = product.reshape(-1, 12)
        trace = flat[:, 0] + flat[:, 5] + flat[:, 10]
        flat[:, _DIAGONAL_3X4] += (1e-9 * trace + 1e-12)[:, None]
        step = solve(product[..., :3], product[..., 3:])[..., 0]
        norm = np.sqrt(einsum("bi,bi->b", step, step))
        # a poorly conditioned node trades bias for distance freely: bound the step
        step *= np.minimum(1.0, MAX_PLACEMENT_STEP_M / np.maximum(norm, 1e-300))[:, None]
        x = x + step if moving.all() else np.where(moving[:, None], x + step, x)
        moving &= np.abs(step).max(axis=1) >= 1e-6
    x = x.reshape(-1, 2, 3)
    ok = live & np.isfinite(x).all(-1) & (np.abs(x[..., 2]) <= 2 * BIAS_GRID_M[-1])
    xo = np.where(ok[..., None], x, 0.0)
    diff = xo[..., None, :2] - anchors  # (S, 2, N, 2)
    span = np.sqrt(einsum("sjni,sjni->sjn", diff, diff))
    cost = (w[:, None, :] * (rows[:, None, :] - span - xo[..., 2:3]) ** 2).sum(axis=-1)
    cost = np.where(ok, cost, np.inf)
    pick = np.argmin(cost, axis=1)  # ties keep the grid start, as the first of the two
    chosen = x[each, pick]
    found = ok.any(1)
    placed[sel] = np.where(found[:, None], chosen[:, :2], grid_pos)
    bias[sel] = np.where(found, chosen[:, 2], grid_bias)
    return placed, bias


def _least_squares_2d(normal: np.ndarray, proj: np.ndarray) -> np.ndarray:
    """Minimum-norm solutions of ``normal[s] @ x = proj[s, g]`` for symmetric (S, 2, 2) ``normal`` (the
    normal equations of a linear least-squares problem); (S, G, 2)."""
    flat = normal.reshape(-1, 4)
    a, b, c = flat[:, 0], flat[:, 1], flat[:, 3]
    det = a * c - b * b
    regular = det > 1e-12 * (a + c) ** 2
    # the adjugate [[c, -b], [-b, a]]: the matrix reversed on both axes, off-diagonal signs flipped
    inverse = normal[:, ::-1, ::-1] * _ADJUGATE_SIGNS / np.where(regular, det, 1.0)[:, None, None]
    if not regular.all():  # collinear anchors: the pseudo-inverse gives lstsq's minimum-norm solution
        inverse[~regular] = np.linalg.pinv(normal[~regular])
    return np.matmul(proj, inverse)  # inverse is symmetric


_ADJUGATE_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0]])
_LINK_SIGNS = np.array([[1.0], [-1.0]])
"""A link's Jacobian entries on its first and its second node, times its unit vector."""


def batch_fits(n_fitted: int, offset_estimated: bool) -> bool:
    """Whether a frame fitting ``n_fitted`` nodes is tested as one dense batch (see
    :data:`MAX_BATCH_PARAMETERS`)."""
    return 2 * n_fitted + int(offset_estimated) + 1 <= MAX_BATCH_PARAMETERS


def _scattered_normal_equations(pi, pj, n_pos, size, touches, estimate_offset, weights):
    """``(unit, resid, active) -> (J^T W J, J^T W r)`` of the fits ``active``, assembled link by link as
    :class:`agent.estimation.refine.NormalAssembler` does for large systems (each node's link terms summed
    in scatter order, :class:`agent.estimation.refine.LinkSums`; the offset and bias columns apart), for
    all the fits at once: the cost grows with the links, not with the links times the parameters squared
    as the product of dense Jacobians does."""
    n2 = n_pos
    extras = size - n2
    sums = link_sums(np.stack([pi, pj], axis=1), n2 // 2, extras)
    columns = [np.ones_like(touches)] if estimate_offset else []
    extra = np.stack([*columns, touches], axis=2)  # (K, M, extras): the offset and bias columns

    def assemble(unit, resid, active):
        count = len(active)
        normal = np.zeros((count, size, size))
        grad = np.zeros((count, size))
        e = extra[active]
        we = sums.assemble(weights[active], unit, resid, e, normal, grad)
        normal[:, n2:, n2:] = np.matmul(we.transpose(0, 2, 1), e)
        grad[:, n2:] = einsum("kme,km->ke", we, resid)
        return normal, grad

    return assemble


def fit_batch(
    dist: np.ndarray,
    starts: np.ndarray,
    *,
    nodes,
    offset: float | None,
    bias_nodes=None,
    bias_init: np.ndarray | None = None,
    drops: list[set[tuple[int, int]]] | None = None,
    max_iterations: int = 30,
    tolerance: float = 1e-4,
) -> list[Fit]:
    """K linear least-squares fits of the same nodes, each with its own start, bias node and dropped links.

    The batched form, for every k, of ``fit(dist, starts[k], nodes=nodes, loss=Loss.LINEAR, offset=offset,
    bias_nodes=(bias_nodes[k],), bias_init=(bias_init[k],), drop=drops[k])`` (no bias where ``bias_nodes[k]``
    is negative): the same damped Gauss-Newton (regularised normal equations, step halving on the cost,
    stop on the step norm), each fit stopping on its own. A dropped link is a link of weight zero.

    Args:
        dist: (N, N) measured ranges, NaN where missing.
        starts: (K, N, 2) start positions, finite for every node in ``nodes``.
        nodes: indices of the nodes to fit.
        offset: known common range offset, or None to estimate it.
        bias_nodes: (K,) the node given a free bias in each fit (one of ``nodes``; negative: none); default
            none.
        bias_init: (K,) start values of the biases (NaN or None: 0).
        drops: K sets of links (i, j), i < j, to leave out; default none.
        max_iterations, tolerance: stopping rule on the step (metres).

    Returns:
        One :class:`Fit` per start, in order.
    """
    nodes = np.asarray(nodes, dtype=int)
    starts = np.asarray(starts, dtype=float)
    k_count, n = starts.shape[0], dist.shape[0]
    if k_count == 0:
        return []
    biased = np.full(k_count, -1) if bias_nodes is None else np.asarray(bias_nodes, dtype=int).reshape(-1)
    pairs = links_of(dist, nodes)
    local = np.full(n, -1)
    local[nodes] = np.arange(len(nodes))
    lp = local[pairs]
    pi, pj = lp[:, 0], lp[:, 1]
    m = len(pairs)
    weights = np.ones((k_count, m))
    dropping = drops is not None and any(drops)  # without drops every weight is 1 and goes unused
    if dropping:
        codes = pairs[:, 0] * n + pairs[:, 1]
        for k, drop in enumerate(drops):
            if drop:
                weights[k, np.isin(codes, [a * n + b for a, b in drop])] = 0.0
    estimate_offset = offset is None
    fixed = 0.0 if offset is None else float(offset)
    measured = dist[pairs[:, 0], pairs[:, 1]] - fixed
    n_pos = 2 * len(nodes)
    size = n_pos + int(estimate_offset) + 1
    bias_local = np.where(biased >= 0, local[np.maximum(biased, 0)], -1)
    touches = (lp[None, :, :] == bias_local[:, None, None]).any(2).astype(float)  # (K, M) links of the node
    # the regularisation of the one-fit code, whose system has no bias column when there is no bias
    sizes = size - (biased < 0)

    theta = np.zeros((k_count, size))
    theta[:, :n_pos] = starts[:, nodes].reshape(k_count, n_pos)
    if bias_init is not None:
        theta[:, -1] = finite_values(np.asarray(bias_init, dtype=float))
    theta[biased < 0, -1] = 0.0

    if size <= _DENSE_MAX_SIZE:
        jac = np.zeros((k_count, m, size))
        if estimate_offset:
            jac[:, :, n_pos] = 1.0
        jac[:, :, -1] = touches
        # each link's entries (ux, uy) at its first node's columns, (-ux, -uy) at its second's
        ends = np.stack([2 * pi, 2 * pj], axis=1)  # (M, 2)
        jac_index = ((np.arange(m) * size)[:, None, None] + ends[..., None] + np.arange(2)).reshape(-1)

        def normal_equations(unit, resid, active):
            count = len(active)
            ja = jac if count == k_count else jac[active]  # the unit columns are rewritten each time
            ja.reshape(count, m * size)[:, jac_index] = (unit[:, :, None, :] * _LINK_SIGNS).reshape(count, -1)
            weighted = ja * weights[active][..., None] if dropping else ja
            return np.matmul(weighted.transpose(0, 2, 1), ja), einsum("kmp,km->kp", weighted, resid)

    else:
        normal_equations = _scattered_normal_equations(pi, pj, n_pos, size, touches, estimate_offset, weights)

    ends_flat = np.concatenate([pi, pj])

    def predict(params, which):
        ends = params[:, :n_pos].reshape(len(which), -1, 2).take(ends_flat, axis=1)
        diff = ends[:, :m] - ends[:, m:]
        d = np.sqrt(einsum("kmi,kmi->km", diff, diff))
        diff /= np.where(d > 1e-12, d, 1.0)[..., None]
        pred = d + params[:, -1:] * (touches if len(which) == k_count else touches.take(which, axis=0))
        if estimate_offset:
            pred += params[:, n_pos : n_pos + 1]
        return pred, diff

    def cost(resid, which):
        if not dropping:
            return einsum("km,km->k", resid, resid)
        return einsum("km,km,km->k", resid, resid, weights[which])

    everyone = np.arange(k_count)
    pred, unit = predict(theta, everyone)
    resid = measured - pred
    current = cost(resid, everyone)
    iterations = np.zeros(k_count, int)
    active = everyone
    for it in range(1, max_iterations + 1):
        if not len(active):
            break
        iterations[active] = it
        normal, grad = normal_equations(unit, resid, active)
        reg = 1e-9 * normal.trace(axis1=1, axis2=2) / sizes[active] + 1e-12
        normal.reshape(len(active), size * size)[:, :: size + 1] += reg[:, None]  # its diagonal (a new array)
        step = solve(normal, grad[..., None])[..., 0]
        # Step halving on the cost, each fit on its own (six tries, as in the one-fit code).
        base = theta[active]
        trial = base + step
        pred_t, unit_t = predict(trial, active)
        resid_t = measured - pred_t
        cost_t = cost(resid_t, active)
        accepted = cost_t <= current[active] * (1 + 1e-12)
        for _ in range(5):
            if accepted.all():
                break
            retry = np.nonzero(~accepted)[0]
            step[retry] *= 0.5
            trial[retry] = base[retry] + step[retry]
            p_r, u_r = predict(trial[retry], active[retry])
            resid_t[retry] = measured - p_r
            unit_t[retry] = u_r
            cost_t[retry] = cost(resid_t[retry], active[retry])
            accepted[retry] = cost_t[retry] <= current[active[retry]] * (1 + 1e-12)
        # The accepted fits move on; the others stop here (no step lowered their cost).
        if accepted.all():  # (the usual iteration: every fit takes its step)
            theta[active] = trial
            current[active] = cost_t
            going = np.abs(step).max(axis=1) >= tolerance
            if going.all():
                unit, resid = unit_t, resid_t
                continue
            still = np.nonzero(going)[0]
        else:
            keep = np.nonzero(accepted)[0]
            moved = active[keep]
            theta[moved] = trial[keep]
            current[moved] = cost_t[keep]
            still = keep[np.abs(step[keep]).max(axis=1) >= tolerance]
        active = active[still]
        unit, resid = unit_t[still], resid_t[still]

    pred, _ = predict(theta, everyone)
    residuals = measured - pred
    out = []
    for k in range(k_count):
        used = weights[k] > 0
        positions = np.full((n, 2), np.nan)
        positions[nodes] = theta[k, :n_pos].reshape(-1, 2)
        fitted_offset = fixed + (float(theta[k, n_pos]) if estimate_offset else 0.0)
        biases = {int(biased[k]): float(theta[k, -1])} if biased[k] >= 0 else {}
        out.append(
            Fit(
                positions,
                fitted_offset,
                biases,
                pairs[used],
                residuals[k, used],
                np.ones(int(used.sum())),
                int(iterations[k]),
            )
        )
    return out
