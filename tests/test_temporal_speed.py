"""The evidence detector's fast paths: detectors sharing frame objects, frame evidence, warm starts.

Agents of one process hand their detectors the same :class:`FrameEvidence` objects; a detector then takes
what another detector in the same state computed from the frame's memo. These tests check that this never
changes a detector's output.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.estimation import Estimate, EstimationError, EstimatorConfig, Method, estimate
from agent.estimation.pipeline import check_distances
from agent.estimation.refine import Loss, fit
from agent.estimation.temporal import (
    MEMO_SIZE,
    EvidenceConfig,
    EvidenceDetector,
    FrameEvidence,
    _range_basis,
    frame_evidence,
)
from agent.tracker import (
    WARM_START_GRID_M,
    FrameEstimator,
    WarmStarts,
    canonical_start,
    placed_positions,
    to_record,
    warm_start,
)
from firmware.faults import ReplyTimingFault
from sim_harness.evidence_study import frame_config, sweep_scenario
from sim_harness.shared_estimates import SharedEstimates
from sim_harness.simulate import simulate

PERIOD = 0.1


def _outputs(out):
    return (out.alarmed, out.biases, out.links, out.scores, out.new, out.released)


@pytest.fixture(scope="module")
def recorded():
    """The detector inputs ``(t, evidence, n_nodes)`` of a replay in which node 4 ranges 0.6 m long from
    1.5 s to 4.5 s (alarmed, then released by the step back)."""
    scenario = replace(
        sweep_scenario(0.6, "4", 7.0), faults=(ReplyTimingFault("4", 0.6, start_s=1.5, end_s=4.5),)
    )
    result = simulate(scenario, 7)
    engine = FrameEstimator(frame_config("temporal"))
    inputs = []
    update = engine.detector.update

    def record(t, evidence, n_nodes=None):
        inputs.append((t, evidence, n_nodes))
        return update(t, evidence, n_nodes)

    engine.detector.update = record
    ms = result.measurements
    cursor = 0
    for k in range(1, int(scenario.duration_s / PERIOD)):
        now = k * PERIOD
        start = cursor
        while cursor < len(ms) and ms[cursor].t <= now:
            cursor += 1
        engine.add(ms[start:cursor])
        engine.frame(now, result.ids)
    return inputs


def _copy(evidence: FrameEvidence) -> FrameEvidence:
    """The same frame as a new object (an empty memo of its own)."""
    return replace(evidence)


@pytest.mark.slow
def test_detectors_sharing_frames_should_decide_as_detectors_with_frames_of_their_own(recorded):
    cfg = EvidenceConfig()
    first, second, alone = EvidenceDetector(cfg), EvidenceDetector(cfg), EvidenceDetector(cfg)
    # Another configuration handed the same objects must not take results computed for the first one.
    strict = EvidenceDetector(replace(cfg, step_threshold=4.0, link_threshold=6.0))
    strict_alone = EvidenceDetector(strict.config)
    seen_new, seen_released = set(), set()
    for t, evidence, n in recorded:
        a = first.update(t, evidence, n)
        assert _outputs(second.update(t, evidence, n)) == _outputs(a)
        assert _outputs(alone.update(t, _copy(evidence), n)) == _outputs(a)
        assert _outputs(strict.update(t, evidence, n)) == _outputs(strict_alone.update(t, _copy(evidence), n))
        seen_new.update(a.new)
        seen_released.update(a.released)
    assert "4" in seen_new and "4" in seen_released
    # The second detector took the first one's state instead of computing its own.
    assert second._state is first._state and alone._state is not first._state


@pytest.mark.slow
def test_a_detector_whose_state_diverged_should_decide_as_a_twin_with_frames_of_its_own(recorded):
    cfg = EvidenceConfig()
    first, diverged, twin = EvidenceDetector(cfg), EvidenceDetector(cfg), EvidenceDetector(cfg)
    for k, (t, evidence, n) in enumerate(recorded):
        if k == 5:  # judged faulty outside the detector (a plain one-frame test)
            diverged.remember("2", 0.5, t)
            twin.remember("2", 0.5, t)
        first.update(t, evidence, n)
        assert _outputs(diverged.update(t, evidence, n)) == _outputs(twin.update(t, _copy(evidence), n))
    assert diverged._state is not first._state


@pytest.mark.slow
def test_a_frame_object_handed_over_again_and_again_should_keep_a_bounded_memo(recorded):
    _, evidence, n = recorded[len(recorded) // 2]
    shared, alone = EvidenceDetector(), EvidenceDetector()
    for k in range(3 * MEMO_SIZE):
        t = k * PERIOD
        assert _outputs(shared.update(t, evidence, n)) == _outputs(alone.update(t, _copy(evidence), n))
        assert len(evidence.memo) <= MEMO_SIZE


def test_frame_evidence_should_symmetrise_the_distance_matrix_it_is_given():
    rng = np.random.default_rng(11)
    ids = tuple(str(k) for k in range(1, 8))
    pos = rng.uniform(0.0, 8.0, (7, 2))
    true = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    raw = true + rng.normal(0.0, 0.07, true.shape)  # the two directions of a pair differ
    raw[0, 3] = np.nan  # one direction missing
    np.fill_diagonal(raw, np.nan)
    a = frame_evidence(raw, ids, pos, 0.0, 0.07, alarmed=("6",))
    b = frame_evidence(check_distances(raw, ids), ids, pos, 0.0, 0.07, alarmed=("6",))
    assert a.ranges == b.ranges and a.links == b.links and a.nodes.keys() == b.nodes.keys()
    for node, ev in a.nodes.items():
        assert ev.peers == b.nodes[node].peers
        assert np.array_equal(ev.residuals, b.nodes[node].residuals)
        assert np.array_equal(ev.projection, b.nodes[node].projection)
    assert a.alarmed.keys() == b.alarmed.keys() == {"6"}
    assert a.alarmed["6"].bias == b.alarmed["6"].bias
    assert a.ranges[("1", "4")] == raw[3, 0]
    raw[2, 5] = -1.0
    with pytest.raises(EstimationError, match="negative"):
        frame_evidence(raw, ids, pos, 0.0, 0.07)


def test_warm_starts_should_be_those_of_the_previous_placed_positions():
    ids = ("1", "2", "3", "4")
    rng = np.random.default_rng(2)
    positions = rng.uniform(0.0, 8.0, (4, 2))
    cases = {
        "placed": positions,
        "one unplaced": np.where(np.arange(4)[:, None] == 2, np.nan, positions),
        "diverged": positions * 1e5,
    }
    for name, pos in cases.items():
        last = Estimate(ids, pos, (), np.zeros(4), 0.07, 0.0)
        for order in (ids, ids[::-1], ids[:3], ()):
            starts = WarmStarts()
            starts.keep(last)
            expected = warm_start(placed_positions(last), order)
            got = starts.start(order)
            assert (got is None) == (expected is None), (name, order)
            if got is not None:
                assert np.array_equal(got, expected) and got is not pos, (name, order)
    starts = WarmStarts()
    assert starts.start(ids) is None
    starts.keep(Estimate(ids, positions, (), np.zeros(4), 0.07, 0.0))
    starts.forget("3")
    assert starts.start(ids) is None
    assert np.array_equal(starts.start(("1", "2", "4")), positions[[0, 1, 3]])


def test_agents_sharing_an_exact_memo_should_compute_each_frame_once():
    # Identical inputs give bit-identical estimator and evidence arguments (warm start included), so the
    # second agent's frames all come from the memo.
    result = simulate(sweep_scenario(0.6, "4", 3.0), 3)
    memo = SharedEstimates()
    cfg = frame_config("temporal")
    agents = [FrameEstimator(cfg, estimator=memo, evidence=memo.frame_evidence) for _ in range(2)]
    ms = result.measurements
    cursor = 0
    frames = int(3.0 / PERIOD) - 1
    for k in range(1, frames + 1):
        now = k * PERIOD
        start = cursor
        while cursor < len(ms) and ms[cursor].t <= now:
            cursor += 1
        records = []
        for agent in agents:
            agent.add(ms[start:cursor])
            records.append(to_record(now, agent.frame(now, result.ids)))
        assert records[0] == records[1]
    assert memo.misses == memo.hits == 2 * frames


def _rigid_motion(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random rotation (mirrored half of the time) and translation."""
    angle = rng.uniform(-np.pi, np.pi)
    turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    if rng.random() < 0.5:
        turn = turn @ np.diag([1.0, -1.0])
    return turn, rng.uniform(-50.0, 50.0, 2)


def test_canonical_start_should_be_the_same_whatever_the_frame_of_the_warm_start():
    rng = np.random.default_rng(11)
    for n in (3, 5, 8, 32):
        for _ in range(10):
            init = rng.uniform(0.0, 20.0, (n, 2))
            turn, shift = _rigid_motion(rng)
            canonical, gauge = canonical_start(init)
            moved, _ = canonical_start(init @ turn.T + shift)
            assert canonical.tobytes() == moved.tobytes(), n
            assert not np.signbit(canonical[canonical == 0.0]).any()  # no -0.0 to break byte equality
            assert np.allclose(canonical, np.round(canonical / WARM_START_GRID_M) * WARM_START_GRID_M)
            # the gauge moves an estimate from the canonical start back onto the warm start
            back = gauge.restore(Estimate(tuple(map(str, range(n))), canonical, (), np.zeros(n), 0.07, 0.0))
            assert np.abs(back.positions - init).max() <= WARM_START_GRID_M
    assert canonical_start(None) == (None, None)


def test_agents_whose_frames_differ_by_a_rigid_motion_should_share_the_next_frame():
    # Two agents hold the same ranges, but one carries its relative frame rotated, mirrored and shifted
    # (as after a frame it once computed on its own): the next frame is computed once for both, each
    # agent gets it in its own frame, and its shape is the other's.
    result = simulate(sweep_scenario(0.6, "4", 2.0), 5)
    memo = SharedEstimates()
    agents = [FrameEstimator(frame_config("mlat+refine"), estimator=memo) for _ in range(2)]
    ms = result.measurements
    turn, shift = _rigid_motion(np.random.default_rng(3))
    turn = turn @ np.diag([1.0, -1.0]) if np.linalg.det(turn) > 0 else turn  # mirrored, to be sure
    cursor = 0
    for k in range(1, 11):
        now = k * PERIOD
        start = cursor
        while cursor < len(ms) and ms[cursor].t <= now:
            cursor += 1
        for agent in agents:
            agent.add(ms[start:cursor])
        misses = memo.misses
        first, second = (agent.frame(now, result.ids) for agent in agents)
        if k > 1:
            assert memo.misses == misses + 1, k
            assert np.allclose(second.positions, first.positions @ turn.T + shift, atol=1e-9), k
            assert second.excluded == first.excluded and np.array_equal(second.scores, first.scores)
        if k == 1:
            moved = replace(second, positions=second.positions @ turn.T + shift)
            agents[1]._starts.keep(moved)


def _range_jacobian(xy: np.ndarray, links: np.ndarray, offset: bool) -> np.ndarray:
    diff = xy[links[:, 0]] - xy[links[:, 1]]
    unit = diff / np.linalg.norm(diff, axis=1)[:, None]
    rows = np.arange(len(links))
    jac = np.zeros((len(links), 2 * len(xy) + int(offset)))
    for end, sign in ((0, 1.0), (1, -1.0)):
        jac[rows, 2 * links[:, end]] = sign * unit[:, 0]
        jac[rows, 2 * links[:, end] + 1] = sign * unit[:, 1]
    if offset:
        jac[:, -1] = 1.0
    return jac


def _svd_projection(jac: np.ndarray) -> np.ndarray:
    u, s, _ = np.linalg.svd(jac, full_matrices=False)
    u = u[:, : int(np.sum(s > 1e-8 * s[0]))]
    return u @ u.T


@pytest.mark.parametrize("n", [4, 8, 16, 32])
@pytest.mark.parametrize("offset", [False, True])
def test_the_range_basis_should_project_as_the_svd_of_the_jacobian_does(n, offset):
    rng = np.random.default_rng(n)
    xy = rng.uniform(0.0, 10.0, (n, 2))
    links = np.array(np.triu_indices(n, 1)).T
    links = links[rng.random(len(links)) < 0.8] if n > 4 else links  # some ranges missing
    jac = _range_jacobian(xy, links, offset)
    basis = _range_basis(jac, xy)
    assert basis.shape[1] == jac.shape[1]  # the closed-form gauge, not the SVD
    assert np.abs(basis @ basis.T - _svd_projection(jac)).max() < 1e-9


def test_the_range_basis_should_fall_back_to_the_svd_where_geometry_leaves_more_freedom():
    # node 4 has a single link: it can swing about node 0, a fourth null direction of the Jacobian
    xy = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0], [3.0, 4.0], [-2.0, 1.0]])
    links = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3], [0, 4]])
    jac = _range_jacobian(xy, links, True)
    basis = _range_basis(jac, xy)
    assert basis.shape[1] == np.linalg.matrix_rank(jac) < jac.shape[1] - 3
    assert np.abs(basis @ basis.T - _svd_projection(jac)).max() < 1e-9


def _frame(seed: int, n: int = 8):
    rng = np.random.default_rng(seed)
    ids = tuple(str(k) for k in range(1, n + 1))
    pos = rng.uniform(0.0, 8.0, (n, 2))
    true = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    noise = np.triu(rng.normal(0.0, 0.07, true.shape), 1)
    return ids, pos, check_distances(true + noise + noise.T, ids)


def _same_evidence(a: FrameEvidence, b: FrameEvidence, tolerance: float) -> None:
    assert a.nodes.keys() == b.nodes.keys() and a.links.keys() == b.links.keys()
    for node, ev in a.nodes.items():
        assert np.abs(ev.residuals - b.nodes[node].residuals).max() <= tolerance
        assert np.abs(ev.projection - b.nodes[node].projection).max() <= max(tolerance, 1e-9)


def test_frame_evidence_should_take_the_estimators_fault_free_fit_as_its_own():
    ids, pos, dist = _frame(5)
    start = pos + np.random.default_rng(6).normal(0.0, 0.05, pos.shape)
    own = fit(dist, start, loss=Loss.LINEAR, offset=None)
    fresh = frame_evidence(dist, ids, start, 0.0, 0.07, estimate_offset=True)
    reused = frame_evidence(dist, ids, start, 0.0, 0.07, estimate_offset=True, fault_free=own)
    _same_evidence(fresh, reused, 1e-5)
    # the fit is taken as it is: its positions are the evidence's
    assert all(np.array_equal(reused.positions[ids[k]], own.positions[k]) for k in range(len(ids)))


@pytest.mark.parametrize("case", ["other nodes", "biased", "other offset", "poorer"])
def test_frame_evidence_should_fit_again_where_the_fit_handed_over_is_not_of_its_problem(case):
    ids, pos, dist = _frame(7)
    rest = np.array([0, 1, 3, 4, 5, 6, 7])  # the evidence leaves node 3 out
    handed = {
        "other nodes": lambda: fit(dist, pos, loss=Loss.LINEAR, offset=0.0),
        "biased": lambda: fit(dist, pos, nodes=rest, offset=0.0, bias_nodes=(1,)),
        "other offset": lambda: fit(dist, pos, nodes=rest, offset=0.2),
        # stopped far from the minimum: the positions the evidence starts from explain the ranges better
        "poorer": lambda: fit(
            dist, pos + np.random.default_rng(8).normal(0.0, 0.5, pos.shape), nodes=rest, max_iterations=1
        ),
    }[case]()
    alone = frame_evidence(dist, ids, pos, 0.0, 0.07, alarmed=("3",))
    again = frame_evidence(dist, ids, pos, 0.0, 0.07, alarmed=("3",), fault_free=handed)
    _same_evidence(alone, again, 0.0)
    assert again.positions.keys() == alone.positions.keys()
    assert all(np.array_equal(again.positions[k], alone.positions[k]) for k in alone.positions)


def test_an_estimate_should_carry_its_first_fault_free_fit():
    ids, pos, dist = _frame(9)
    dist[2, :] += 1.0
    dist[:, 2] += 1.0
    dist[2, 2] = 0.0
    config = EstimatorConfig(range_offset="auto")
    result = estimate(dist, ids, config, init=pos, exclude=("5",))
    first = result.fault_free
    assert first is not None and not first.biases
    assert np.isnan(first.positions[4]).all() and np.isfinite(np.delete(first.positions, 4, 0)).all()
    assert first.rss == fit(dist, pos, nodes=np.array([0, 1, 2, 3, 5, 6, 7]), offset=None).rss
    assert estimate(dist, ids, replace(config, method=Method.MLAT)).fault_free is None
