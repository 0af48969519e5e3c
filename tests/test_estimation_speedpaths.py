"""The fast paths of the estimation core agree with their general counterparts."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimation import geometry, layouts, refine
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
