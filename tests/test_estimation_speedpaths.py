"""The fast paths of the estimation core agree with their general counterparts."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimation import detect, geometry, hypotheses, layouts, refine
from agent.estimation.detect import dispersion_scores, total_dispersion
from agent.estimation.layouts import align_layouts, build_layouts


def _layout_frame(n: int, seed: int, missing: float = 0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 1, (n, 2)) * [8.0, 9.0]
    dist = geometry.pairwise_distances(truth)
    noise = np.triu(rng.normal(0, 0.07, dist.shape), 1)
    dist = np.abs(dist + noise + noise.T)
    if missing:
        gone = np.triu(rng.uniform(size=dist.shape) < missing, 1)
        dist[gone | gone.T] = np.nan
    np.fill_diagonal(dist, 0.0)
    return dist


@pytest.mark.parametrize("reflection", [True, False])
def test_planar_alignment_should_match_the_svd_path(reflection):
    rng = np.random.default_rng(3)
    source = rng.normal(size=(40, 7, 2))
    source[5, 2:] = np.nan  # two usable points: rank-deficient cross-covariance
    source[6, 1:] = np.nan  # one usable point: identity
    mirror = np.where(rng.uniform(size=40) < 0.5, -1.0, 1.0)
    angle = rng.uniform(0, 2 * np.pi, 40)
    rot = np.stack([np.cos(angle), -np.sin(angle), mirror * np.sin(angle), mirror * np.cos(angle)], 1)
    target = np.einsum("bij,bnj->bni", rot.reshape(-1, 2, 2), source) + rng.normal(0, 0.05, source.shape)
    weights = rng.uniform(0.5, 2.0, (40, 7))
    valid = ~(np.isnan(source).any(-1) | np.isnan(target).any(-1))
    w = np.where(valid, weights, 0.0)
    wsum = w.sum(-1)
    safe = np.where(wsum > 0, wsum, 1.0)
    src = np.where(valid[..., None], source, 0.0)
    tgt = np.where(valid[..., None], target, 0.0)
    few = (valid.sum(-1) < 2) | (wsum <= 0)
    r_fast, t_fast = geometry.align_rigid_batch(source, target, weights, reflection)
    r_svd, t_svd = geometry._align_rigid_svd(src, tgt, w, safe, few, reflection)
    np.testing.assert_allclose(r_fast, r_svd, atol=1e-12)
    np.testing.assert_allclose(t_fast, t_svd, atol=1e-12)
    np.testing.assert_array_equal(r_fast[6], np.eye(2))


def test_planar_apply_rigid_should_match_the_general_formula():
    rng = np.random.default_rng(4)
    points = rng.normal(size=(5, 9, 2))
    rot = rng.normal(size=(5, 2, 2))
    trans = rng.normal(size=(5, 2))
    expected = np.einsum("...ij,...nj->...ni", rot, points) + trans[..., None, :]
    np.testing.assert_allclose(geometry.apply_rigid(points, rot, trans), expected, atol=1e-14)


def test_dense_and_scattered_normal_equations_should_agree(monkeypatch):
    rng = np.random.default_rng(5)
    n = 9
    pos = rng.uniform(0, 8, (n, 2))
    pairs = np.stack(np.triu_indices(n, 1), axis=1)
    extra = refine._extra_columns(pairs, 2, np.array([0, -1, 1, -1, -1, -1, -1, -1, -1]), True)
    _, unit = refine._unit_vectors(pos, pairs)
    weights = rng.uniform(0.2, 1.0, len(pairs))
    resid = rng.normal(0, 0.1, len(pairs))
    dense = refine.NormalAssembler(n, pairs, extra)
    assert dense.dense
    monkeypatch.setattr(refine, "_DENSE_MAX_SIZE", 0)
    scattered = refine.NormalAssembler(n, pairs, extra)
    assert not scattered.dense
    for got, want in zip(dense(unit, weights, resid), scattered(unit, weights, resid), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)


def _scatter_indices(pairs: np.ndarray, size: int, extras: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each link's terms go in a normal system of ``size`` unknowns (two per node, then ``extras``
    columns such as an offset and a bias): ``(index, grad_index, cross_index)`` into the flattened
    ``J^T W J`` (the link's four 2x2 blocks), the node part of ``J^T W r`` and the flattened node-by-extra
    block: adding each link's terms at these indices in order (``np.bincount``) is the reference that
    :class:`agent.estimation.refine.LinkSums` reproduces bit for bit."""
    i2 = 2 * pairs[:, :1]
    j2 = 2 * pairs[:, 1:]
    r_idx = np.array([0, 0, 1, 1])
    c_idx = np.array([0, 1, 0, 1])
    blocks = [
        (i2 + r_idx) * size + (i2 + c_idx),
        (j2 + r_idx) * size + (j2 + c_idx),
        (i2 + r_idx) * size + (j2 + c_idx),
        (j2 + r_idx) * size + (i2 + c_idx),
    ]
    index = np.concatenate(blocks).ravel()
    grad_index = np.concatenate([i2 + np.arange(2), j2 + np.arange(2)]).ravel()
    cross_index = (grad_index[:, None] * extras + np.arange(extras)).ravel()
    return index, grad_index, cross_index


def _scatter_reference(pairs, n_nodes, weights, unit, resid, extra):
    """Normal equations of one system by adding every link term to its bin in order (np.bincount)."""
    n2, k = 2 * n_nodes, extra.shape[1]
    size = n2 + k
    index, grad_index, cross_index = _scatter_indices(pairs, size, k)
    outer = (weights[:, None, None] * unit[:, :, None] * unit[:, None, :]).reshape(-1, 4)
    values = np.concatenate([outer, outer, -outer, -outer]).ravel()
    normal = np.bincount(index, values, minlength=size * size).reshape(size, size)
    wu = (weights * resid)[:, None] * unit
    grad = np.zeros(size)
    grad[:n2] = np.bincount(grad_index, np.concatenate([wu, -wu]).ravel(), minlength=n2)
    we = weights[:, None] * extra
    cross = we[:, None, :] * unit[:, :, None]
    cross = np.bincount(cross_index, np.concatenate([cross, -cross]).ravel(), minlength=n2 * k).reshape(n2, k)
    normal[:n2, n2:] = cross
    normal[n2:, :n2] = cross.T
    normal[n2:, n2:] = we.T @ extra
    grad[n2:] = we.T @ resid
    return normal, grad


def _assert_bitwise_equal(got, want):
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))  # signed zeros too


@pytest.mark.parametrize(("n", "missing", "extras"), [(5, 0.0, 1), (12, 0.3, 2), (24, 0.1, 0), (31, 0.0, 3)])
def test_link_sums_should_add_in_scatter_order_bit_for_bit(n, missing, extras):
    rng = np.random.default_rng(n)
    pairs = refine.links_of(_layout_frame(n, n, missing))
    pos = rng.uniform(0, 8, (n, 2))
    _, unit = refine._unit_vectors(pos, pairs)
    batch = 3
    weights = rng.uniform(0.0, 1.0, (batch, len(pairs)))
    weights[rng.uniform(size=weights.shape) < 0.2] = 0.0  # zero weights give signed zeros
    resid = rng.normal(0, 0.1, (batch, len(pairs)))
    units = unit[None] * rng.choice([-1.0, 1.0], (batch, len(pairs), 2))
    extra = rng.integers(0, 2, (batch, len(pairs), extras)).astype(float)
    sums = refine.LinkSums(pairs, n, extras)
    size = 2 * n + extras
    normal, grad = np.zeros((batch, size, size)), np.zeros((batch, size))
    we = sums.assemble(weights, units, resid, extra, normal, grad)
    for b in range(batch):
        want_normal, want_grad = _scatter_reference(pairs, n, weights[b], units[b], resid[b], extra[b])
        if extras:
            normal[b, 2 * n :, 2 * n :] = we[b].T @ extra[b]
            grad[b, 2 * n :] = we[b].T @ resid[b]
        _assert_bitwise_equal(normal[b], want_normal)
        _assert_bitwise_equal(grad[b], want_grad)
        one_normal, one_grad = np.zeros((size, size)), np.zeros(size)
        sums.assemble(weights[b], units[b], resid[b], extra[b], one_normal, one_grad)
        _assert_bitwise_equal(one_normal[: 2 * n], normal[b, : 2 * n])  # batched as one at a time


@pytest.mark.parametrize("offset", [True, False])
def test_bias_test_assembly_should_match_the_general_one_bit_for_bit(offset):
    n = 26
    dist, _, start = _biased_frame(n, 31, node=3, bias=0.6, missing=0.15)
    result = refine.fit(
        dist, start, nodes=np.arange(1, n), loss=refine.Loss.HUBER, offset=None if offset else 0.0
    )
    nodes = np.unique(result.pairs)
    local = np.full(n, -1)
    local[nodes] = np.arange(len(nodes))
    lp = local[result.pairs]
    _, unit = refine._unit_vectors(result.positions[nodes], lp)
    indicator = refine._extra_columns(lp, len(nodes), np.arange(len(nodes)), offset)
    got = detect._indicator_normal_equations(lp, len(nodes), unit, indicator, result, offset)
    want = _scatter_reference(lp, len(nodes), result.weights, unit, result.residuals, indicator)
    for g, w in zip(got, want, strict=True):
        _assert_bitwise_equal(g, w)


def test_bias_placement_should_not_depend_on_the_other_nodes_placed():
    dist, _, start = _biased_frame(14, 17, node=5, bias=0.9, missing=0.1)
    nodes = [5, 0, 9, 13]
    together = hypotheses.place_with_bias(dist, start, nodes, 0.0, start[nodes] + 0.3)
    for k, node in enumerate(nodes):
        alone = hypotheses.place_with_bias(dist, start, [node], 0.0, start[[node]] + 0.3)
        np.testing.assert_array_equal(alone[0][0], together[0][k])
        np.testing.assert_array_equal(alone[1][0], together[1][k])
    assert together[1][0] == pytest.approx(0.9, abs=0.3)


def test_links_of_should_leave_out_dropped_links_only():
    dist = _layout_frame(6, 6)
    dist[0, 3] = dist[3, 0] = np.nan
    pairs = refine.links_of(dist, drop={(1, 2), (4, 5), (9, 10)})
    got = {tuple(int(v) for v in p) for p in pairs}
    expected = {(i, j) for i in range(6) for j in range(i + 1, 6)} - {(0, 3), (1, 2), (4, 5)}
    assert got == expected


@pytest.mark.parametrize(("n", "missing"), [(6, 0.0), (10, 0.2), (16, 0.1)])
def test_dispersion_drop_should_equal_leaving_each_nodes_layouts_out(n, missing):
    alignment = align_layouts(build_layouts(_layout_frame(n, n, missing)))
    bases = alignment.layouts.bases
    aligned = alignment.layouts.points
    sd = total_dispersion(aligned, np.ones(len(bases), bool))
    expected = np.zeros(n)
    for i in range(n):
        keep = (bases[:, 0] != i) & (bases[:, 1] != i)
        expected[i] = sd - total_dispersion(aligned, keep) if keep.any() else 0.0
    np.testing.assert_allclose(dispersion_scores(alignment, n).dispersion_drop, expected, atol=1e-9)


def test_nanmedian_should_match_numpy():
    rng = np.random.default_rng(8)
    values = rng.normal(size=(11, 5, 2))
    values[rng.uniform(size=values.shape) < 0.3] = np.nan
    values[:, 0, 0] = np.nan
    with np.errstate(invalid="ignore"), pytest.warns(RuntimeWarning):
        expected = np.nanmedian(values, axis=0)
    np.testing.assert_array_equal(layouts._nanmedian(values), expected)


def test_sign_sweeps_should_not_change_once_signs_settle():
    dist = _layout_frame(12, 12, 0.1)
    two = build_layouts(dist, sign_sweeps=2)
    many = build_layouts(dist, sign_sweeps=6)
    settled = np.isclose(two.points, many.points, equal_nan=True).all((1, 2))
    assert settled.mean() > 0.9
    one = build_layouts(dist, sign_sweeps=1)
    flipped = ~np.isclose(one.points, two.points, equal_nan=True).all((1, 2))
    # A layout that did not change in the first sweep is left as it is by the second.
    zero = build_layouts(dist, sign_sweeps=0)
    unchanged = np.isclose(zero.points, one.points, equal_nan=True).all((1, 2))
    assert not (flipped & unchanged).any()


def _biased_frame(n: int, seed: int, node: int, bias: float, missing: float = 0.0):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 1, (n, 2)) * [8.0, 9.0]
    dist = _layout_frame(n, seed, missing)
    np.fill_diagonal(dist, np.nan)
    dist[node] += bias
    dist[:, node] += bias
    start = truth + rng.normal(0, 0.2, truth.shape)
    return dist, truth, start


@pytest.mark.parametrize(
    ("n", "offset", "missing"),
    # 30 nodes: systems beyond refine._DENSE_MAX_SIZE, assembled by scattering each link's blocks
    [(8, 0.0, 0.0), (8, None, 0.0), (12, 0.1, 0.2), (30, None, 0.1), (30, 0.05, 0.0)],
)
def test_batched_bias_fits_should_match_one_fit_each(n, offset, missing):
    dist, _, start = _biased_frame(n, 5 + n, node=2, bias=0.8, missing=missing)
    nodes = np.arange(n)
    candidates = np.array([2, 0, 5, 7])
    rng = np.random.default_rng(9)
    starts = start[None] + rng.normal(0, 0.05, (len(candidates), n, 2))
    bias_init = np.array([0.5, np.nan, -0.2, 0.0])
    batched = hypotheses.fit_batch(
        dist, starts, nodes=nodes, offset=offset, bias_nodes=candidates, bias_init=bias_init
    )
    for k, node in enumerate(candidates):
        one = refine.fit(
            dist,
            starts[k],
            nodes=nodes,
            loss=refine.Loss.LINEAR,
            offset=offset,
            bias_nodes=(int(node),),
            bias_init=None if np.isnan(bias_init[k]) else (float(bias_init[k]),),
        )
        got = batched[k]
        assert got.iterations == one.iterations
        np.testing.assert_allclose(got.positions, one.positions, atol=1e-6)  # gauge: rounding
        np.testing.assert_allclose(got.rss, one.rss, rtol=1e-8, atol=1e-12)
        assert got.biases.keys() == one.biases.keys()
        assert got.biases[int(node)] == pytest.approx(one.biases[int(node)], abs=1e-7)
        assert got.offset == pytest.approx(one.offset, abs=1e-8)
        np.testing.assert_array_equal(got.pairs, one.pairs)
    if offset is not None:  # (an estimated offset trades with a corner node's bias in 8 nodes)
        # the true node's own bias explains the most
        assert min(batched, key=lambda f: f.rss) is batched[0]
        assert batched[0].biases[2] == pytest.approx(0.8, abs=0.2)


@pytest.mark.parametrize("n", [9, 28])
def test_batched_fits_with_dropped_links_should_match_one_fit_each(n):
    dist, _, start = _biased_frame(n, 21, node=4, bias=0.0, missing=0.1)
    dist[1, 6] += 1.5
    dist[6, 1] += 1.5
    nodes = np.array([k for k in range(n) if k != 7])  # node 7 left out
    drops = [set(), {(1, 6)}, {(1, 6), (0, 3)}, {(2, 7)}]  # (2, 7) touches a node outside the fit
    starts = np.repeat(start[None], len(drops), axis=0)
    batched = hypotheses.fit_batch(dist, starts, nodes=nodes, offset=None, drops=drops)
    for got, drop in zip(batched, drops, strict=True):
        one = refine.fit(dist, start, nodes=nodes, loss=refine.Loss.LINEAR, offset=None, drop=drop)
        np.testing.assert_array_equal(got.pairs, one.pairs)
        np.testing.assert_allclose(got.residuals, one.residuals, atol=1e-7)
        np.testing.assert_allclose(got.positions, one.positions, atol=1e-6, equal_nan=True)
        assert got.biases == {}
    if n == 9:  # with 28 nodes the noise of the other links outweighs the one bad link
        assert batched[1].rss < 0.2 * batched[0].rss  # dropping the bad link explains it


def test_bias_placement_should_recover_position_and_bias_from_exact_ranges():
    rng = np.random.default_rng(12)
    truth = rng.uniform(0, 10, (8, 2))
    dist = geometry.pairwise_distances(truth)
    np.fill_diagonal(dist, np.nan)
    nodes = np.array([1, 3, 6])
    biases = np.array([0.7, -0.4, 2.2])
    for node, bias in zip(nodes, biases, strict=True):
        dist[node] += bias
        dist[:, node] += bias  # the anchors' own rows stay exact where they meet a placed node
    # each node is placed against the exact positions of the others, from a poor guess
    guesses = truth[nodes] + rng.normal(0, 1.5, (3, 2))
    for k, node in enumerate(nodes):
        others = dist.copy()
        for j, other in enumerate(nodes):
            if other != node:
                others[other] -= biases[j]
                others[:, other] -= biases[j]
        placed, bias = hypotheses.place_with_bias(others, truth, [node], 0.0, guesses[k : k + 1])
        np.testing.assert_allclose(placed[0], truth[node], atol=1e-5)
        assert bias[0] == pytest.approx(biases[k], abs=1e-5)


def test_bias_placement_should_keep_the_guess_without_three_anchors():
    truth = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0], [5.0, 5.0]])
    dist = geometry.pairwise_distances(truth)
    positions = truth.copy()
    positions[2] = np.nan  # node 3 sees only nodes 0 and 1 placed
    placed, bias = hypotheses.place_with_bias(dist, positions, [3, 0], 0.0, np.array([[9.0, 9.0], [0.1, 0]]))
    np.testing.assert_array_equal(placed[0], [9.0, 9.0])
    assert np.isnan(bias[0])
    assert np.isnan(bias[1])  # node 0 also has only two placed anchors (1 and 3)


def test_bias_placement_should_handle_collinear_anchors():
    anchors = np.array([[0.0, 0.0], [2.0, 0.0], [5.0, 0.0], [9.0, 0.0]])
    node = np.array([[3.0, 4.0]])
    truth = np.vstack([anchors, node])
    dist = geometry.pairwise_distances(truth)
    dist[4] += 0.5
    dist[:, 4] += 0.5
    placed, bias = hypotheses.place_with_bias(dist, truth, [4], 0.0, np.array([[3.5, 3.0]]))
    assert np.isfinite(placed).all()
    # collinear anchors cannot tell the node from its mirror image; the distance to the line is right
    assert abs(placed[0, 1]) == pytest.approx(4.0, abs=1e-4)
    assert bias[0] == pytest.approx(0.5, abs=1e-4)


def test_the_kernels_without_numpys_wrappers_should_give_its_bits():
    rng = np.random.default_rng(11)
    a = rng.normal(size=(50, 3, 3)) + 3.0 * np.eye(3)
    b = rng.normal(size=(50, 3, 1))
    assert np.array_equal(refine.solve(a, b), np.linalg.solve(a, b))
    x = rng.normal(size=(6, 4, 2))
    assert np.array_equal(refine.einsum("wmi,wmi->wm", x, x), np.einsum("wmi,wmi->wm", x, x))
    values = np.array([np.nan, np.inf, -np.inf, 1.5, -0.0])
    assert np.array_equal(refine.finite_values(values), np.nan_to_num(values))
    with pytest.raises(np.linalg.LinAlgError):
        refine.solve(np.zeros((1, 2, 2)), np.ones((1, 2, 1)))
