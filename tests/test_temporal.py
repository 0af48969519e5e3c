"""Accumulated detection evidence: the detector's state machine, its statistics, and seeded simulated runs."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.estimation import EstimationError
from agent.estimation.temporal import (
    EvidenceConfig,
    EvidenceDetector,
    FrameEvidence,
    NodeEvidence,
    max_alarms,
    node_link_llr,
)
from agent.tracker import FrameConfig, FrameEstimator
from sim_harness.evidence_study import frame_config, replay_result, sweep_scenario
from sim_harness.scenarios import NLOS_NODE, get_scenario
from sim_harness.simulate import simulate

SIGMA = 0.07
IDS = tuple(str(k) for k in range(1, 8))
PERIOD = 0.1


def _layout() -> np.ndarray:
    return np.random.default_rng(3).uniform(0.0, 8.0, size=(len(IDS), 2))


def _range_evidence(t: float, bias: dict[str, float], rng: np.random.Generator) -> FrameEvidence:
    """Ranges only (no fit): true distances of a static layout plus noise plus node biases."""
    pos = _layout()
    ranges = {}
    for a in range(len(IDS)):
        for b in range(a + 1, len(IDS)):
            d = float(np.linalg.norm(pos[a] - pos[b]))
            d += bias.get(IDS[a], 0.0) + bias.get(IDS[b], 0.0) + rng.normal(0.0, SIGMA)
            ranges[(IDS[a], IDS[b])] = d
    return FrameEvidence({}, {}, {}, SIGMA, ranges)


def _run(detector, schedule, frames, start=0, seed=0):
    """Feed ``frames`` frames; ``schedule(k)`` gives the node biases of frame k. Returns alarm sets."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(start, start + frames):
        out.append(set(detector.update(k * PERIOD, _range_evidence(k * PERIOD, schedule(k), rng)).alarmed))
    return out


def test_step_on_all_links_of_a_node_should_alarm_it_within_the_lag_and_release_it_after_the_step_back():
    cfg = EvidenceConfig()
    detector = EvidenceDetector(cfg)
    alarms = _run(detector, lambda k: {"3": 0.3} if 20 <= k < 60 else {}, 90)
    onset = next(k for k, a in enumerate(alarms) if "3" in a)
    assert 20 <= onset <= 20 + cfg.jump_lag
    assert all(a == {"3"} for a in alarms[onset:60])
    release = next(k for k in range(60, 90) if "3" not in alarms[k])
    assert release <= 60 + cfg.jump_lag
    assert all(not a for a in alarms[release:])
    assert not any(alarms[:20])


def test_tracked_bias_should_grow_to_the_full_step_while_the_alarm_settles():
    detector = EvidenceDetector(EvidenceConfig())
    _run(detector, lambda k: {"4": 0.5} if k >= 15 else {}, 25)
    assert detector.bias("4") == pytest.approx(0.5, abs=0.1)


def test_step_below_the_threshold_should_not_alarm_and_a_small_step_back_should_not_release():
    cfg = EvidenceConfig()
    # 0.05 m on 6 links: median step about 2 standard errors, below the threshold of 6.
    detector = EvidenceDetector(cfg)
    assert not any(_run(detector, lambda k: {"2": 0.05} if k >= 15 else {}, 40))
    # Alarmed at 0.6 m; dropping to 0.45 m is a step back of a quarter of the bias: still alarmed.
    detector = EvidenceDetector(cfg)
    alarms = _run(detector, lambda k: {"2": 0.6} if 15 <= k < 40 else ({"2": 0.45} if k >= 40 else {}), 60)
    assert all("2" in a for a in alarms[20:])


def test_gap_should_clear_the_range_histories_so_no_step_spans_it():
    detector = EvidenceDetector(EvidenceConfig())
    assert not any(_run(detector, lambda k: {}, 20))
    # After a gap of 2 s the node is biased from the first frame on: no history, so no step to see.
    alarms = _run(detector, lambda k: {"5": 0.8}, 20, start=40)
    assert not any(alarms)
    # Without the gap the same change is a step.
    detector = EvidenceDetector(EvidenceConfig())
    assert any(_run(detector, lambda k: {"5": 0.8} if k >= 20 else {}, 40))


def test_two_nodes_stepping_together_should_both_be_alarmed_up_to_the_redundancy_limit():
    detector = EvidenceDetector(EvidenceConfig())
    alarms = _run(detector, lambda k: {"2": 0.5, "6": 0.7} if k >= 20 else {}, 30)
    assert alarms[-1] == {"2", "6"}
    assert max_alarms(7) == 2 and max_alarms(8) == 2 and max_alarms(10) == 3 and max_alarms(5) == 0
    detector = EvidenceDetector(EvidenceConfig())
    alarms = _run(detector, lambda k: {"2": 0.5, "6": 0.7, "7": 0.9} if k >= 20 else {}, 30)
    assert len(alarms[-1]) == 2


def test_time_going_back_should_be_an_error():
    detector = EvidenceDetector()
    detector.update(1.0, _range_evidence(1.0, {}, np.random.default_rng(0)))
    with pytest.raises(EstimationError, match="time went back"):
        detector.update(0.5, _range_evidence(0.5, {}, np.random.default_rng(0)))


def test_config_should_reject_bad_values():
    with pytest.raises(EstimationError, match="windows"):
        EvidenceConfig(windows=(0, 2))
    with pytest.raises(EstimationError, match="onset"):
        EvidenceConfig(onset=-1.0)


# ---------------------------------------------------------------------------- windowed likelihood ratio


def _node_evidence(residuals: np.ndarray) -> FrameEvidence:
    m = len(residuals)
    peers = tuple(str(k) for k in range(2, m + 2))
    return FrameEvidence({"1": NodeEvidence(peers, residuals, np.eye(m))}, {}, {}, 0.1)


def test_node_link_llr_should_credit_a_node_bias_beyond_its_k_worst_links_only():
    # Identity projection, bias 0.1 on all 6 links: node + 2 links explains 6 b^2, 2 links 2 b^2.
    llr, bias, links = node_link_llr(np.full(6, 0.1), np.eye(6), 0.1, 2)
    assert llr == pytest.approx(4 * 0.01 / 0.02)
    assert bias == pytest.approx(0.1)
    # Bias on two links only (NLOS-like): the two links explain everything, nothing left for the node.
    r = np.array([0.3, 0.0, 0.25, 0.0, 0.0, 0.0])
    llr, _, links = node_link_llr(r, np.eye(6), 0.1, 2)
    assert llr == pytest.approx(0.0, abs=1e-9)
    assert set(links) == {0, 2}


def test_windowed_onset_should_alarm_after_ceil_onset_over_rate_frames_for_constant_evidence():
    # Per-frame rate e = 2 (see above); onset 9 -> alarm at the 5th frame.
    cfg = EvidenceConfig(windows=tuple(range(1, 17)), onset=9.0)
    detector = EvidenceDetector(cfg)
    alarmed_at = None
    for k in range(12):
        out = detector.update(k * PERIOD, _node_evidence(np.full(6, 0.1)), n_nodes=8)
        if out.alarmed and alarmed_at is None:
            alarmed_at = k + 1
    assert alarmed_at == math.ceil(9.0 / 2.0)


def test_windowed_onset_should_never_alarm_for_persistent_bias_on_two_links():
    detector = EvidenceDetector(EvidenceConfig(onset=9.0))
    r = np.array([0.3, 0.0, 0.25, 0.0, 0.0, 0.0])
    for k in range(40):
        out = detector.update(k * PERIOD, _node_evidence(r), n_nodes=8)
        assert not out.alarmed


# ------------------------------------------------------------------------------------- simulated runs


def test_accumulated_evidence_should_catch_a_peripheral_fault_that_per_frame_detection_misses():
    # Node 4 ranges 0.3 m long from 1.5 s; in this layout a fault-free fit hides it (about 1 sigma).
    result = simulate(sweep_scenario(0.3, "4", 4.0), 100)
    faulty = [t for t, _ in result.observability]
    assert np.median([v for _, v in result.observability]) < 5.0

    def rate(method):
        frames = replay_result(result, frame_config(method))
        fault = [f for f in frames if f.t >= faulty[0] + 0.1]
        nominal = [f for f in frames if f.t < faulty[0]]
        return np.mean([f.excluded == ("4",) for f in fault]), np.mean([bool(f.excluded) for f in nominal])

    per_frame, _ = rate("mlat+refine")
    temporal, false_alarms = rate("temporal")
    assert per_frame < 0.2
    assert temporal > 0.9
    assert false_alarms == 0.0


def test_accumulated_evidence_should_not_exclude_the_nlos_node_of_a_nominal_run():
    scenario = replace(get_scenario("nominal-nlos"), duration_s=15.0)
    result = simulate(scenario, 1)
    frames = replay_result(result, frame_config("temporal"))
    excluded = sum(NLOS_NODE in f.excluded for f in frames)
    assert excluded == 0
    assert any(NLOS_NODE in link for f in frames for link in f.links)


def test_repair_should_keep_the_faulty_node_placed_with_its_bias_reported():
    result = simulate(sweep_scenario(0.8, "7", 3.0), 101)
    engine = FrameEstimator(replace(frame_config("temporal"), repair=True))
    assert isinstance(engine.config, FrameConfig)
    ms = result.measurements
    cursor = 0
    last = None
    for k in range(1, 30):
        now = k * PERIOD
        start = cursor
        while cursor < len(ms) and ms[cursor].t <= now:
            cursor += 1
        engine.add(ms[start:cursor])
        last = engine.frame(now, result.ids)
    assert last is not None and last.excluded == ("7",)
    assert last.biases["7"] == pytest.approx(0.8, abs=0.15)
    assert np.isfinite(last.positions[result.ids.index("7")]).all()


def test_end_of_a_negative_fault_on_the_nlos_node_should_not_start_a_new_alarm():
    # Node 5 (NLOS links) reads 0.5-1.5 m short from 29.4 s to 36.7 s in this run; the step back at the
    # end of the fault must end it, not be taken for a new positive fault.
    scenario = replace(get_scenario("negative-bias"), duration_s=45.0)
    result = simulate(scenario, 0)
    frames = replay_result(result, frame_config("temporal"))
    labels = dict(result.label_rows())
    changes = sorted(labels)

    def faulty_at(t):
        current = frozenset()
        for start in changes:
            if start <= t:
                current = frozenset(labels[start])
        return current

    settled = [f for f in frames if all(abs(f.t - c) > 0.25 for c in changes)]
    nominal = [f for f in settled if not faulty_at(f.t)]
    fault = [f for f in settled if faulty_at(f.t)]
    assert np.mean([bool(f.excluded) for f in nominal]) <= 0.01
    assert np.mean([set(f.excluded) == set(faulty_at(f.t)) for f in fault]) >= 0.9
