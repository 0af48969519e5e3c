"""The estimation core: exact recovery, detection in observable frames, false alarms, edge cases."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.estimation import (
    EstimationError,
    EstimatorConfig,
    Loss,
    Method,
    RangeTable,
    Solver,
    align_layouts,
    aligned_errors,
    build_layouts,
    crb_position_rmse,
    estimate,
    fault_observability,
    fit,
    pairwise_distances,
)
from agent.estimation.rangetable import ReportColumns
from protocol.logs import natural_key
from protocol.messages import Measurement
from protocol.types import RangeMeasurement

SIGMA = 0.07
ARENA = np.array([8.0, 9.0])


def random_layout(rng: np.random.Generator, n: int, min_sep: float = 0.5) -> np.ndarray:
    """Points in the 8 m x 9 m arena at least ``min_sep`` apart and not all collinear."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0, 1, 2) * ARENA
        if all(np.linalg.norm(p - q) >= min_sep for q in pts):
            pts.append(p)
    return np.array(pts)


def noisy(dist: np.ndarray, rng: np.random.Generator, sigma: float = SIGMA) -> np.ndarray:
    noise = np.triu(rng.normal(0.0, sigma, dist.shape), 1)
    out = np.abs(dist + noise + noise.T)
    np.fill_diagonal(out, 0.0)
    return out


def biased(dist: np.ndarray, node: int, bias: float) -> np.ndarray:
    out = dist.copy()
    out[node, :] += bias
    out[:, node] += bias
    np.fill_diagonal(out, 0.0)
    return out


def ids_for(n: int) -> list[str]:
    return [str(k + 1) for k in range(n)]


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(4, 24))
def test_noise_free_layouts_should_match_truth_up_to_a_rigid_motion(seed, n):
    truth = random_layout(np.random.default_rng(seed), n)
    layouts = build_layouts(pairwise_distances(truth))
    assert len(layouts.bases) > 0
    for points in layouts.points:
        assert np.nanmax(aligned_errors(points, truth)) < 1e-6  # mirror signs resolved in every layout
    consensus = align_layouts(layouts).consensus
    assert np.max(aligned_errors(consensus, truth)) < 1e-6


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(4, 24), method=st.sampled_from(list(Method)))
def test_noise_free_estimate_should_be_exact_for_every_method(seed, n, method):
    truth = random_layout(np.random.default_rng(seed), n)
    result = estimate(pairwise_distances(truth), ids_for(n), EstimatorConfig(method=method, sigma=SIGMA))
    tolerance = 1e-3 if method is Method.GD else 1e-6
    assert np.max(aligned_errors(result.positions, truth)) < tolerance
    assert result.excluded == ()


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(5, 12))
def test_result_should_not_depend_on_node_order_or_names(seed, n):
    rng = np.random.default_rng(seed)
    truth = random_layout(rng, n)
    dist = biased(noisy(pairwise_distances(truth), rng), 2, 1.2)
    config = EstimatorConfig(sigma=SIGMA)
    base = estimate(dist, ids_for(n), config)
    perm = rng.permutation(n)
    names = [f"robot-{chr(97 + k)}" for k in range(n)]
    shuffled = estimate(dist[np.ix_(perm, perm)], [names[k] for k in perm], config)
    rename = dict(zip(ids_for(n), names, strict=True))
    assert sorted(shuffled.excluded) == sorted(rename[x] for x in base.excluded)
    back = np.empty_like(shuffled.positions)
    back[perm] = shuffled.positions
    assert np.max(aligned_errors(back, base.positions)) < 1e-4


def detection_trials(seed: int, frames: int):
    """Fault frames: one node with a 0.3-1.5 m bias on all its ranges, with observability of each frame."""
    rng = np.random.default_rng(seed)
    ids = ids_for(8)
    for _ in range(frames):
        truth = random_layout(rng, 8)
        clean = pairwise_distances(truth)
        node = int(rng.integers(8))
        bias = float(rng.uniform(0.3, 1.5))
        faulty = biased(clean, node, bias)
        result = estimate(noisy(faulty, rng), ids, EstimatorConfig(sigma=SIGMA))
        yield ids[node], result, fault_observability(truth, faulty, SIGMA), truth


@pytest.mark.slow
def test_biased_node_should_be_flagged_in_clearly_observable_frames():
    outcomes = [
        (result.excluded[:1] == (node,), obs)
        for node, result, obs, _ in detection_trials(seed=11, frames=500)
    ]
    observable = [hit for hit, obs in outcomes if obs >= 10.0]
    assert len(observable) >= 100
    # One frame cannot tell a peripheral node's bias from a few bad links; the default resolves that
    # ambiguity in favour of the links (an honest node with NLOS links must not be excluded), which costs
    # some clearly observable node faults (measured: 0.832 on this seed with up to 3 links tolerated).
    assert np.mean(observable) >= 0.8


@pytest.mark.slow
def test_nominal_frames_should_rarely_exclude_anyone():
    rng = np.random.default_rng(12)
    false_exclusions = 0
    frames = 400
    for _ in range(frames):
        truth = random_layout(rng, 8)
        result = estimate(noisy(pairwise_distances(truth), rng), ids_for(8), EstimatorConfig(sigma=SIGMA))
        false_exclusions += bool(result.excluded)
    assert false_exclusions / frames <= 0.005


@pytest.mark.slow
def test_nlos_on_one_or_two_links_should_not_exclude_the_node():
    rng = np.random.default_rng(13)
    excluded = 0
    reported = 0
    frames = 300
    for k in range(frames):
        truth = random_layout(rng, 8)
        dist = noisy(pairwise_distances(truth), rng)
        node = int(rng.integers(8))
        peers = rng.choice([p for p in range(8) if p != node], size=1 + k % 2, replace=False)
        for p in peers:
            extra = rng.uniform(0.3, 0.8)
            dist[node, p] += extra
            dist[p, node] += extra
        result = estimate(dist, ids_for(8), EstimatorConfig(sigma=SIGMA))
        excluded += str(node + 1) in result.excluded
        reported += any(str(node + 1) in link for link in result.links)
    assert excluded / frames <= 0.01
    assert reported / frames >= 0.5  # the bad links are reported instead


@pytest.mark.slow
def test_honest_error_should_stay_close_to_the_cramer_rao_bound():
    rng = np.random.default_rng(14)
    ratios = []
    for _ in range(150):
        truth = random_layout(rng, 8)
        # the offset known (none), as the bound assumes: estimating it costs about 5 % more error
        config = EstimatorConfig(sigma=SIGMA, range_offset=0.0)
        result = estimate(noisy(pairwise_distances(truth), rng), ids_for(8), config)
        rmse = np.sqrt(np.mean(aligned_errors(result.positions, truth) ** 2))
        ratios.append((rmse**2, crb_position_rmse(truth, SIGMA) ** 2))
    mse, bound = np.sum(ratios, axis=0)
    assert np.sqrt(mse / bound) <= 1.1


def test_common_offset_should_be_estimated_with_auto():
    rng = np.random.default_rng(15)
    truth = random_layout(rng, 8)
    dist = noisy(pairwise_distances(truth), rng) + 0.35
    np.fill_diagonal(dist, 0.0)
    result = estimate(dist, ids_for(8), EstimatorConfig(sigma=SIGMA, range_offset="auto"))
    assert abs(result.offset - 0.35) < 0.05
    assert np.max(aligned_errors(result.positions, truth)) < 0.25


def test_offset_fitted_with_a_biased_node_should_not_take_up_its_bias():
    rng = np.random.default_rng(15)
    truth = random_layout(rng, 8)
    dist = biased(noisy(pairwise_distances(truth), rng) + 0.2, 0, 1.0)
    np.fill_diagonal(dist, 0.0)
    config = EstimatorConfig(sigma=SIGMA, range_offset="auto", max_exclusions=0, score_hypotheses=True)
    result = estimate(dist, ids_for(8), config)
    assert result.offset > 0.25  # the fault-free fit lends the offset part of the node's bias
    assert result.node_offset is not None and abs(result.node_offset - 0.2) < 0.05
    clean = noisy(pairwise_distances(truth), rng) + 0.2
    np.fill_diagonal(clean, 0.0)
    assert estimate(clean, ids_for(8), config).node_offset is None  # no node beyond the threshold


def test_a_refit_with_a_nodes_bias_should_report_the_noise_it_leaves():
    # a biased node's own refit explains its frame: it leaves the ranges' noise. Where one link of other
    # nodes reads 1.5 m long (NLOS), every node's refit leaves a noise well beyond it
    rng = np.random.default_rng(15)
    truth = random_layout(rng, 8)
    config = EstimatorConfig(sigma=SIGMA, max_exclusions=0, score_hypotheses=True, range_offset=0.0)
    faulty = biased(noisy(pairwise_distances(truth), rng), 0, 1.0)
    np.fill_diagonal(faulty, 0.0)
    result = estimate(faulty, ids_for(8), config)
    assert set(result.hypothesis_noise) == set(result.hypotheses) and "1" in result.hypotheses
    assert result.hypothesis_noise["1"] < 1.5 * SIGMA
    nlos = noisy(pairwise_distances(truth), rng)
    nlos[5, 6] += 1.5
    nlos[6, 5] = nlos[5, 6]
    np.fill_diagonal(nlos, 0.0)
    result = estimate(nlos, ids_for(8), config)
    others = {node: noise for node, noise in result.hypothesis_noise.items() if node not in ("6", "7")}
    assert others and min(others.values()) > 1.5 * SIGMA


def test_a_followed_node_should_be_refitted_in_a_frame_that_probes_no_node():
    # a clean frame whose fault-free fit cannot put a probe beyond the probe threshold probes no node;
    # a followed node is still refitted with its own bias, and only it
    rng = np.random.default_rng(15)
    truth = random_layout(rng, 8)
    dist = noisy(pairwise_distances(truth), rng)
    np.fill_diagonal(dist, 0.0)
    gated = EstimatorConfig(
        sigma=SIGMA, max_exclusions=0, score_hypotheses=True, range_offset=0.0, probe_threshold=1e3
    )
    assert estimate(dist, ids_for(8), gated).hypotheses == {}
    followed = estimate(dist, ids_for(8), replace(gated, follow=("3",)))
    assert set(followed.hypotheses) == set(followed.hypothesis_noise) == {"3"}
    # a followed node that is excluded or unknown to the frame is not refitted
    assert estimate(dist, ids_for(8), replace(gated, follow=("3", "9")), exclude=("3",)).hypotheses == {}
    # in a frame that probes, the followed node joins the probed ones
    probing = estimate(dist, ids_for(8), replace(gated, probe_threshold=None, follow=("3",)))
    assert "3" in probing.hypotheses and len(probing.hypotheses) == 3


def test_numpy_and_scipy_solvers_should_agree():
    rng = np.random.default_rng(16)
    truth = random_layout(rng, 10)
    dist = noisy(pairwise_distances(truth), rng)
    start = truth + rng.normal(0, 0.2, truth.shape)
    for loss in Loss:
        ours = fit(dist, start, loss=loss, scale=0.1, offset=None, solver=Solver.NUMPY, tolerance=1e-8)
        ref = fit(dist, start, loss=loss, scale=0.1, offset=None, solver=Solver.SCIPY)
        assert np.max(aligned_errors(ours.positions, ref.positions)) < 1e-4
        assert abs(ours.offset - ref.offset) < 1e-5


def test_observability_should_separate_visible_and_absorbable_faults():
    truth = np.array([[0, 0], [6, 0], [6, 6], [0, 6], [3, 3]], float)
    clean = pairwise_distances(truth)
    assert fault_observability(truth, clean, SIGMA) < 1e-6
    assert fault_observability(truth, biased(clean, 4, 0.5), SIGMA) > 10  # centre node cannot hide


def test_crb_should_shrink_with_more_nodes_and_scale_with_sigma():
    rng = np.random.default_rng(17)
    small = random_layout(rng, 6)
    assert crb_position_rmse(small, 0.14) == pytest.approx(2 * crb_position_rmse(small, 0.07))
    assert crb_position_rmse(random_layout(rng, 24), 0.07) < crb_position_rmse(small, 0.07)


# ------------------------------------------------------------------------------------------ edge cases


def test_missing_ranges_should_leave_nodes_placed_from_the_rest():
    rng = np.random.default_rng(18)
    truth = random_layout(rng, 8)
    dist = pairwise_distances(truth)
    dist[0, 5] = dist[5, 0] = np.nan
    dist[2, 7] = dist[7, 2] = np.nan
    for method in Method:
        result = estimate(dist, ids_for(8), EstimatorConfig(method=method, sigma=SIGMA))
        assert np.isfinite(result.positions).all()
        assert np.max(aligned_errors(result.positions, truth)) < 1e-3


def test_node_without_ranges_should_be_unplaced_not_fatal():
    truth = random_layout(np.random.default_rng(19), 6)
    dist = pairwise_distances(truth)
    dist[4, :] = dist[:, 4] = np.nan
    dist[4, 4] = 0.0
    for method in Method:
        result = estimate(dist, ids_for(6), EstimatorConfig(method=method, sigma=SIGMA))
        assert np.isnan(result.positions[4]).all()
        others = [0, 1, 2, 3, 5]
        assert np.max(aligned_errors(result.positions[others], truth[others])) < 1e-3


def test_collinear_nodes_should_give_a_result_not_a_crash():
    truth = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [4, 0]], float)
    for method in Method:
        result = estimate(pairwise_distances(truth), ids_for(5), EstimatorConfig(method=method, sigma=SIGMA))
        assert result.positions.shape == (5, 2)
        assert result.excluded == ()


@pytest.mark.parametrize("n", [1, 2, 3])
def test_tiny_swarms_should_be_placed_without_detection(n):
    truth = np.array([[0, 0], [3, 0], [1, 2]], float)[:n]
    result = estimate(pairwise_distances(truth), ids_for(n), EstimatorConfig(sigma=SIGMA))
    assert result.excluded == ()
    assert np.isfinite(result.positions).all()
    if n >= 2:
        assert np.max(aligned_errors(result.positions, truth)) < 1e-6


def test_bad_inputs_should_raise_a_clear_error():
    dist = pairwise_distances(random_layout(np.random.default_rng(20), 4))
    with pytest.raises(EstimationError, match="unique"):
        estimate(dist, ["1", "2", "2", "3"])
    with pytest.raises(EstimationError, match="shape"):
        estimate(dist, ["1", "2", "3"])
    bad = dist.copy()
    bad[0, 1] = -1.0
    with pytest.raises(EstimationError, match="negative"):
        estimate(bad, ids_for(4))
    bad[0, 1] = np.inf
    with pytest.raises(EstimationError, match="infinite"):
        estimate(bad, ids_for(4))


def test_all_missing_should_place_nothing():
    dist = np.full((5, 5), np.nan)
    np.fill_diagonal(dist, 0.0)
    result = estimate(dist, ids_for(5), EstimatorConfig(sigma=SIGMA))
    assert result.excluded == ()
    assert not np.isfinite(result.positions).all()


# ----------------------------------------------------------------------------------------- range table


def test_range_table_should_combine_directions_and_drop_old_values():
    table = RangeTable()
    table.extend(
        [
            RangeMeasurement(0.0, "a", "b", 9.0),
            RangeMeasurement(1.0, "a", "b", 2.0),
            RangeMeasurement(1.1, "b", "a", 2.2),
            RangeMeasurement(0.9, "a", "b", 7.0),  # reordered and older: ignored
            RangeMeasurement(0.2, "a", "c", 3.0),
        ]
    )
    dist = table.snapshot(1.2, max_age=0.5, ids=["a", "b", "c"])
    assert dist[0, 1] == pytest.approx(2.1) and dist[1, 0] == pytest.approx(2.1)
    assert np.isnan(dist[0, 2])
    assert np.all(np.diag(dist) == 0)


def test_range_table_should_project_ranges_between_antennas_at_different_heights_onto_the_plane():
    table = RangeTable(heights={"a": 1.5, "c": 0.0})
    table.extend(
        [
            RangeMeasurement(1.0, "a", "b", 2.5),  # 1.5 m of height: 2 m in the plane
            RangeMeasurement(1.0, "c", "b", 3.0),  # both at 0
            RangeMeasurement(1.0, "a", "c", 1.2),  # shorter than the height difference (noise)
        ]
    )
    ids = ["a", "b", "c", "d"]
    dist = table.snapshot(1.1, max_age=0.5, ids=ids)
    ranges, _ = table.latest(1.1, max_age=0.5, ids=ids)
    for matrix in (dist, ranges):
        assert matrix[0, 1] == matrix[1, 0] == pytest.approx(2.0)
        assert matrix[1, 2] == pytest.approx(3.0)
        assert matrix[0, 2] == 0.0
        assert np.isnan(matrix[3, :3]).all()
    assert np.all(np.diag(dist) == 0) and np.isnan(np.diag(ranges)).all()
    level = RangeTable()
    level.extend([RangeMeasurement(1.0, "a", "b", 2.5)])
    assert level.snapshot(1.1, 0.5, ["a", "b"])[0, 1] == pytest.approx(2.5)


def test_excluded_nodes_should_not_move_the_others_and_get_a_bias():
    rng = np.random.default_rng(21)
    truth = random_layout(rng, 8)
    dist = biased(noisy(pairwise_distances(truth), rng, sigma=0.01), 3, 2.0)
    result = estimate(dist, ids_for(8), EstimatorConfig(sigma=0.01), exclude=["4"])
    honest = [k for k in range(8) if k != 3]
    assert result.excluded[0] == "4"
    assert np.max(aligned_errors(result.positions[honest], truth[honest])) < 0.05
    assert result.biases["4"] == pytest.approx(2.0, abs=0.05)
    with pytest.raises(EstimationError, match="unknown"):
        estimate(dist, ids_for(8), exclude=["nobody"])


def test_glrt_method_should_flag_the_biased_node_without_the_link_check():
    rng = np.random.default_rng(22)
    truth = np.array([[0, 0], [6, 0], [6, 6], [0, 6], [3, 3], [1, 4], [5, 2], [2, 1]], float)
    dist = biased(noisy(pairwise_distances(truth), rng), 4, 0.8)
    result = estimate(dist, ids_for(8), EstimatorConfig(method=Method.GLRT, sigma=SIGMA))
    assert result.excluded == ("5",)
    assert result.method is Method.GLRT


def test_excluded_node_with_collinear_peers_should_stay_bounded():
    # Peers on a line: position along the normal and the node's bias trade off almost freely.
    truth = np.array([[0, 0], [2, 0], [4, 0], [6, 0], [8, 0], [3, 5]], float)
    dist = biased(pairwise_distances(truth), 5, -1.0)
    result = estimate(dist, ids_for(6), EstimatorConfig(sigma=SIGMA), exclude=["6"])
    assert np.isfinite(result.positions).all()
    assert np.abs(result.positions).max() < 100
    assert abs(result.biases.get("6", 0.0)) <= 6.0


def test_node_that_went_silent_should_not_keep_its_old_position():
    rng = np.random.default_rng(23)
    truth = random_layout(rng, 6)
    dist = noisy(pairwise_distances(truth), rng)
    first = estimate(dist, ids_for(6), EstimatorConfig(sigma=SIGMA))
    silent = dist.copy()
    silent[5, :5] = silent[:5, 5] = np.nan
    silent[5, 0] = silent[0, 5] = dist[5, 0]  # one lingering range is not enough to place it
    second = estimate(silent, ids_for(6), EstimatorConfig(sigma=SIGMA), init=first.positions)
    assert np.isnan(second.positions[5]).all()
    assert np.isfinite(second.positions[:5]).all()


def test_range_table_should_refuse_unusable_measurements():
    table = RangeTable()
    bad = [
        RangeMeasurement(0.0, "a", "b", -0.3),  # a node reading far too short
        RangeMeasurement(0.0, "a", "b", float("nan")),
        RangeMeasurement(0.0, "a", "a", 1.0),
        RangeMeasurement(float("inf"), "a", "b", 1.0),
        RangeMeasurement(0.0, "a", "b", 1e9),
    ]
    assert not any(table.add(m) for m in bad)
    assert table.rejected == len(bad) and len(table) == 0
    assert table.add(RangeMeasurement(0.0, "a", "b", 2.0))


class _DictRangeTable:
    """The range table's contract written the plain way (a dict per directed pair), to check it against."""

    def __init__(self) -> None:
        self.latest: dict[tuple[str, str], tuple[float, float]] = {}
        self.nodes: set[str] = set()

    def add(self, t: float, src: str, dst: str, r: float) -> bool:
        if not (np.isfinite(t) and np.isfinite(r) and 0.0 <= r <= 1000.0) or src == dst:
            return False
        held = self.latest.get((src, dst))
        if held is None or t >= held[0]:
            self.latest[(src, dst)] = (t, r)
        self.nodes |= {src, dst}
        return True

    def forget(self, node: str) -> None:
        self.latest = {k: v for k, v in self.latest.items() if node not in k}
        self.nodes.discard(node)

    def prune(self, now: float, max_age: float) -> None:
        self.latest = {k: v for k, v in self.latest.items() if now - v[0] <= max_age}

    def snapshot(self, now: float, max_age: float, ids: list[str]) -> np.ndarray:
        index = {node: k for k, node in enumerate(ids)}
        total, count = np.zeros((len(ids), len(ids))), np.zeros((len(ids), len(ids)))
        for (src, dst), (t, value) in self.latest.items():
            if now - t > max_age or t > now or src not in index or dst not in index:
                continue
            i, j = index[src], index[dst]
            total[i, j] += value
            total[j, i] += value
            count[i, j] += 1
            count[j, i] += 1
        with np.errstate(invalid="ignore", divide="ignore"):
            dist = total / count
        np.fill_diagonal(dist, 0.0)
        return dist


def _report(rng, names, src, now, clean):
    """A random report of ``src``: with ``clean``, distinct peers with usable ranges stamped within the
    window on a 0.1 s grid (equal times across reports); else anything, some outside the window or
    unusable."""
    if clean:
        others = [n for n in names if n != src]
        peers = rng.choice(others, int(rng.integers(1, len(others) + 1)), replace=False) if others else []
        tick = math.floor(now * 10)
        return [
            Measurement(str(p), float(rng.random() * 10), (tick - int(rng.integers(1, 5))) / 10)
            for p in peers
        ]
    ranges = [rng.random() * 10, -1.0, 1e9]
    return [
        Measurement(str(peer), float(rng.choice(ranges)), now - rng.random())
        for peer in rng.choice(names, int(rng.integers(1, 4)))
    ]


@pytest.mark.slow
@pytest.mark.parametrize("columns", [False, True], ids=["one-by-one", "columns"])
def test_range_table_should_match_the_plain_contract_through_growth_forgetting_and_pruning(columns):
    rng = np.random.default_rng(24)
    for _ in range(16):
        table, plain = RangeTable(), _DictRangeTable()
        names = [str(k) for k in range(int(rng.integers(2, 14)))]  # past the first growth of the tables
        now = 0.0
        for _ in range(200):
            now += float(rng.random()) * 0.05
            op = rng.random()
            if op < (0.4 if columns else 0.7):
                src, dst = rng.choice(names, 2)
                t = now - float(rng.random()) * 0.6
                r = float(rng.choice([rng.random() * 10, -1.0, np.nan, 0.0, 1e9]))
                assert table.add_range(t, str(src), str(dst), r) == plain.add(t, str(src), str(dst), r)
            elif op < 0.85:  # a report: measurements of one node
                src = str(rng.choice(names))
                batch = _report(rng, names, src, now, clean=columns and rng.random() < 0.7)
                unordered = bool(rng.random() < 0.5)
                if columns:  # clean reports of known nodes are queued and merged at the next read
                    used, future = table.add_columns(
                        ReportColumns(src, batch), now - 0.5, now - 0.1, unordered
                    )
                else:
                    used, future = table.add_report(src, batch, now - 0.5, now - 0.1, unordered)
                expected = []
                for m in batch:
                    if now - 0.5 <= m.t <= now - 0.1:
                        a, b = sorted((src, m.peer)) if unordered else (src, m.peer)
                        if plain.add(m.t, a, b, m.range_m):
                            expected.append(m.peer)
                assert list(used) == expected and future == sum(m.t > now - 0.1 for m in batch)
            elif op < 0.9:
                node = str(rng.choice(names))
                table.forget(node)
                plain.forget(node)
            elif op < 0.95:
                table.prune(now, 0.4)
                plain.prune(now, 0.4)
            if columns and rng.random() < 0.7:
                continue  # let reports queue up
            size = int(rng.integers(1, len(names) + 1))
            ids = [str(x) for x in rng.choice([*names, "absent"], size, replace=False)]
            expected = plain.snapshot(now, 0.4, ids)
            assert np.array_equal(table.snapshot(now, 0.4, ids), expected, equal_nan=True)
            assert table.nodes == plain.nodes and len(table) == len(plain.latest)
            ordered = table.ordered_nodes()
            assert ordered == tuple(sorted(plain.nodes, key=natural_key))
            expected = plain.snapshot(now, 0.4, list(ordered))
            for _ in range(2):  # the second snapshot of the same ids reuses the positions gathered
                assert np.array_equal(table.snapshot(now, 0.4, ordered), expected, equal_nan=True)


def test_report_columns_should_be_built_once_per_measurement_tuple_and_sender():
    batch = (Measurement("2", 3.0, 1.0), Measurement("3", 4.0, 1.0))
    first = ReportColumns.of("1", batch)
    assert ReportColumns.of("1", batch) is first
    assert first.peers == ("2", "3") and first.t.tolist() == [1.0, 1.0] and first.r.tolist() == [3.0, 4.0]
    assert first.clean
    other = ReportColumns.of("2", batch)  # another sender: its own columns (here a peer is the sender)
    assert other is not first and other.src == "2" and not other.clean
    copy = ReportColumns.of("1", tuple(list(batch)))  # an equal tuple, another object
    assert copy is not first and copy.peers == first.peers


@pytest.mark.parametrize("false_alarm", [1e-6, 1e-3, 1e-2, 0.05])
def test_the_tests_quantiles_should_be_those_of_the_chi_square_and_normal_distributions(false_alarm):
    from scipy.stats import chi2, norm

    from agent.estimation.pipeline import node_threshold, rss_floor, rss_threshold

    for dof in (1, 2, 5, 17, 25, 118, 493, 2013):
        assert rss_threshold(dof, false_alarm) == float(chi2.isf(false_alarm, dof))
        assert rss_floor(dof, false_alarm) == float(chi2.ppf(false_alarm, dof))
    for n in (1, 4, 8, 32):
        assert node_threshold(n, false_alarm) == float(norm.isf(false_alarm / (2 * n)))
