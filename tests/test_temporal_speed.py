"""The evidence detector's fast paths: detectors sharing frame objects, and the batched statistics.

Agents of one process hand their detectors the same :class:`FrameEvidence` objects; a detector then takes
what another detector in the same state computed from the frame's memo. These tests check that this never
changes a detector's output, that detectors whose inputs diverged for a while share again, and that the
vectorised statistics give the floats of their plain definitions.
"""

from __future__ import annotations

import platform
from dataclasses import replace

import numpy as np
import pytest

from agent.core import SharedEstimates
from agent.estimation import Estimate, EstimationError
from agent.estimation.pipeline import check_distances
from agent.estimation.temporal import (
    MEMO_SIZE,
    EvidenceConfig,
    EvidenceDetector,
    FrameEvidence,
    _line_innovations,
    _link_llr,
    _quadratic,
    _Track,
    frame_evidence,
    node_link_llr,
    node_link_llr_batch,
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


def test_detectors_sharing_frames_should_decide_as_detectors_with_frames_of_their_own(recorded):
    cfg = EvidenceConfig()
    first, second, alone = EvidenceDetector(cfg), EvidenceDetector(cfg), EvidenceDetector(cfg)
    # Another configuration handed the same objects must not take results computed for the first one.
    strict = EvidenceDetector(replace(cfg, jump_threshold=4.0, link_threshold=6.0))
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
    # The second detector took the first one's link histories instead of building its own.
    assert second._ranges is first._ranges and second._links is first._links
    assert alone._ranges is not first._ranges and alone._ranges == first._ranges


def test_a_detector_whose_frames_differed_for_a_while_should_share_again_with_the_same_outputs(recorded):
    cfg = EvidenceConfig()
    first, drifted, twin = EvidenceDetector(cfg), EvidenceDetector(cfg), EvidenceDetector(cfg)
    rng = np.random.default_rng(5)
    for k, (t, evidence, n) in enumerate(recorded):
        first.update(t, evidence, n)
        mine = evidence
        if 10 <= k < 13:
            # a few ranges of this agent's frame differ (reports that reached it late)
            ranges = {key: value + float(rng.normal(0.0, 0.02)) for key, value in evidence.ranges.items()}
            mine = replace(evidence, ranges=ranges)
        assert _outputs(drifted.update(t, mine, n)) == _outputs(twin.update(t, _copy(mine), n))
        if 13 <= k < 13 + cfg.jump_history + cfg.jump_lag:
            assert drifted._ranges is not first._ranges  # the changed ranges are still in its histories
    assert drifted._ranges is first._ranges and drifted._links is first._links


def test_a_frame_object_handed_over_again_and_again_should_keep_a_bounded_memo(recorded):
    _, evidence, n = recorded[len(recorded) // 2]
    shared, alone = EvidenceDetector(), EvidenceDetector()
    for k in range(3 * MEMO_SIZE):
        t = k * PERIOD
        assert _outputs(shared.update(t, evidence, n)) == _outputs(alone.update(t, _copy(evidence), n))
        assert len(evidence.memo) <= MEMO_SIZE


def _scalar_innovation(t, past_t, past_d, value, sigma):
    """The line fit of one link in plain Python floats (the definition)."""
    count = len(past_t)
    t_mean = sum(past_t) / count
    d_mean = sum(past_d) / count
    spread = sum((x - t_mean) ** 2 for x in past_t)
    slope = (
        sum((x - t_mean) * (d - d_mean) for x, d in zip(past_t, past_d, strict=True)) / spread
        if spread > 0
        else 0.0
    )
    dt = t - t_mean
    variance = sigma**2 * (1.0 + 1.0 / count + (dt**2 / spread if spread > 0 else 0.0))
    return value - (d_mean + slope * dt), variance


@pytest.mark.parametrize("count", [4, 6, 8])
def test_line_innovations_should_equal_a_plain_float_line_fit_to_the_last_bit(count):
    rng = np.random.default_rng(count)
    for trial in range(40):
        start = float(rng.uniform(0.0, 5000.0))
        if trial == 0:
            past_t = (start,) * count  # no spread: the prediction is the mean
        else:
            past_t = tuple(start + k * PERIOD + float(rng.normal(0.0, 1e-3)) for k in range(count))
        t = past_t[-1] + 2 * PERIOD
        links = int(rng.integers(1, 30))
        base = rng.uniform(0.5, 12.0, links)
        past_d = [tuple((b + rng.normal(0.0, 0.07, count)).tolist()) for b in base]
        values = (base + rng.normal(0.0, 0.07, links)).tolist()
        innovations, variance = _line_innovations(t, past_t, past_d, values, 0.07)
        for d, v, got in zip(past_d, values, innovations, strict=True):
            assert (got, variance) == _scalar_innovation(t, past_t, d, v, 0.07)


@pytest.mark.parametrize("m", [4, 6, 7])
def test_node_link_llr_batch_rows_should_not_depend_on_the_rest_of_the_batch(m):
    rng = np.random.default_rng(m)
    b = 11
    jac = rng.normal(size=(b, m, 2))
    info = np.eye(m) - jac @ np.linalg.pinv(jac)  # residual projections, as a node's windows hold
    raw = rng.normal(0.0, 0.07, (b, m))
    raw[0] += 0.5  # a node bias on every link
    raw[1, :2] += 0.5  # two biased links
    score = np.einsum("bij,bj->bi", info, raw)
    llr, bias, links = node_link_llr_batch(score, info, 0.07, 2)
    for r in range(b):
        one = node_link_llr(score[r], info[r], 0.07, 2)
        assert (llr[r], bias[r], links[r]) == one
        half_llr, half_bias, half_links = node_link_llr_batch(score[r:], info[r:], 0.07, 2)
        assert (half_llr[0], half_bias[0], half_links[0]) == one
    assert llr[0] > llr[1] and len(set(links)) > 1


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


def _stacked_quadratic(score, info):
    """``s^T F^{-1} s`` and ``F^{-1} s`` on stacked (B, p) and (B, p, p) arrays, F with its ridge (the
    definition): NumPy's trace, the adjugate over the stacked matrices, ``np.linalg.solve`` where that is
    singular, NumPy's ``einsum``."""
    p = info.shape[-1]
    with np.errstate(all="ignore"):
        ridge = 1e-9 * (np.trace(info, axis1=1, axis2=2) / p + 1e-12)
        f = info + ridge[:, None, None] * np.eye(p)
        if p == 1:
            sol = score / f[:, 0]
        elif p == 2:
            a, b, c, d = f[:, 0, 0], f[:, 0, 1], f[:, 1, 0], f[:, 1, 1]
            det = a * d - b * c
            sol = np.stack([d * score[:, 0] - b * score[:, 1], a * score[:, 1] - c * score[:, 0]], 1)
            sol = sol / det[:, None]
        else:
            cof = np.empty_like(f)
            for i in range(3):
                for j in range(3):
                    r, c = [k for k in range(3) if k != i], [k for k in range(3) if k != j]
                    cof[:, i, j] = f[:, r[0], c[0]] * f[:, r[1], c[1]] - f[:, r[0], c[1]] * f[:, r[1], c[0]]
            # the adjugate's signs, in the operand order of the closed form
            c00, c01, c02 = cof[:, 0, 0], -cof[:, 0, 1], cof[:, 0, 2]
            c10, c11, c12 = -cof[:, 1, 0], cof[:, 1, 1], -cof[:, 1, 2]
            c20, c21, c22 = cof[:, 2, 0], -cof[:, 2, 1], cof[:, 2, 2]
            det = f[:, 0, 0] * c00 + f[:, 0, 1] * c01 + f[:, 0, 2] * c02
            s0, s1, s2 = score[:, 0], score[:, 1], score[:, 2]
            sol = np.stack(
                [
                    (c00 * s0 + c10 * s1 + c20 * s2) / det,
                    (c01 * s0 + c11 * s1 + c21 * s2) / det,
                    (c02 * s0 + c12 * s1 + c22 * s2) / det,
                ],
                1,
            )
    bad = ~np.isfinite(sol).all(1)
    if bad.any():
        sol[bad] = np.linalg.solve(f[bad], score[bad][..., None])[..., 0]
    return np.einsum("bp,bp->b", score, sol), sol


def _bits(values: np.ndarray) -> bytes:
    """The bytes of an array, NaNs as one pattern (their sign and payload carry no value)."""
    return np.where(np.isnan(values), np.nan, values).tobytes()


@pytest.mark.skipif(
    platform.machine().lower() not in ("x86_64", "amd64"),
    reason="the order of einsum's short dot products is that of NumPy's x86 vector code",
)
@pytest.mark.parametrize("p", [1, 2, 3])
def test_quadratic_by_elements_should_give_the_floats_of_the_stacked_computation(p):
    rng = np.random.default_rng(20 + p)
    for trial in range(30):
        b = int(rng.integers(1, 400))
        score = rng.normal(0.0, 0.1, (b, p)) * 10.0 ** rng.uniform(-3, 3, (b, 1))
        if trial % 3:
            jac = rng.normal(size=(b, p + 3, 2))
            info = (np.eye(p + 3) - jac @ np.linalg.pinv(jac))[:, :p, :p] * rng.uniform(1, 16, (b, 1, 1))
        else:
            info = rng.normal(size=(b, p, p))
        if trial % 5 == 1:
            info[:, :, 0] = info[:, :1, 0]  # singular rows: the linear solve
            score[rng.random(b) < 0.3] = -0.0
        if trial % 5 == 2:
            info[rng.random(info.shape) < 0.05] = np.inf
        expected_value, expected_sol = _stacked_quadratic(score, info)
        with np.errstate(all="ignore"):
            value, sol = _quadratic(score, info)
        assert _bits(value) == _bits(expected_value), trial
        assert _bits(sol) == _bits(expected_sol), trial


def test_reported_links_should_be_those_whose_plain_float_evidence_exceeds_the_threshold(recorded):
    detector = EvidenceDetector()
    checked = 0
    for t, evidence, n in recorded:
        detector.update(t, _copy(evidence), n)
        scale = 2.0 * evidence.sigma**2
        tracks = detector._links
        llrs = {key: _link_llr(tracks[key], detector.config.windows, scale) for key in evidence.links}
        for threshold in sorted(llrs.values())[-3:]:
            # a threshold at a link's own evidence, and just below it: the comparisons closest to a tie
            for level in (threshold, np.nextafter(threshold, 0.0)):
                if not level > 0.0:
                    continue
                probe = EvidenceDetector(replace(detector.config, link_threshold=float(level)))
                probe._links = {
                    key: _Track(track.times[:-1], track.values[:-1], track.info[:-1])
                    for key, track in tracks.items()
                    if key in evidence.links and len(track.times) > 1
                }
                if len(probe._links) != len(evidence.links):
                    continue
                _, reported = probe._step_links(t, evidence)
                assert reported == tuple(sorted(k for k, v in llrs.items() if v > level))
                checked += 1
    assert checked > 100
