"""Accumulated detection evidence: the detector's state machine, its statistics, and seeded simulated runs."""

from __future__ import annotations

import gc
import weakref
from dataclasses import replace

import numpy as np
import pytest

from agent.cli import bundled_path, default_frame_config
from agent.estimation import EstimationError
from agent.estimation.temporal import (
    BLOCKED_NLOS_M,
    BLOCKED_WINDOW,
    SEEN_TWICE_Z,
    AlarmedEvidence,
    EvidenceConfig,
    EvidenceDetector,
    FrameEvidence,
    NodeEvidence,
    _Alarm,
    _Apart,
    _bent,
    _cancels_level,
    _common_bias,
    _Faint,
    _frame_costs,
    _grew,
    _hidden,
    _Innovations,
    _innovations,
    _leaned_back,
    _least_window,
    _Links,
    _long_links,
    _marked_links,
    _moved,
    _node_steps,
    _onset_after_all,
    _place_frames,
    _refuted,
    _shared,
    _State,
    _Step,
    _step_seen_twice,
    max_alarms,
)
from agent.replay import replay
from agent.tracker import FrameConfig, FrameEstimator
from firmware.faults import ReplyTimingFault
from protocol.logs import RangeLog, read_range_log
from sim_harness.evidence_study import frame_config, replay_result, sweep_scenario
from sim_harness.scenarios import NLOS_NODE, FaultPlan, Placement, get_scenario
from sim_harness.simulate import simulate
from sim_harness.stress import run_repetition

SIGMA = 0.07
IDS = tuple(str(k) for k in range(1, 8))
PERIOD = 0.1


def _layout() -> np.ndarray:
    return np.random.default_rng(3).uniform(0.0, 8.0, size=(len(IDS), 2))


def _range_evidence(
    t: float,
    bias: dict[str, float],
    rng: np.random.Generator,
    links: dict[tuple[str, str], float] | None = None,
    noise: float = SIGMA,
) -> FrameEvidence:
    """Ranges only (no fit): true distances of a static layout plus noise, node biases and link biases.
    The evidence says its noise is :data:`SIGMA` whatever ``noise`` the ranges really have."""
    pos = _layout()
    ranges = {}
    for a in range(len(IDS)):
        for b in range(a + 1, len(IDS)):
            d = float(np.linalg.norm(pos[a] - pos[b]))
            d += bias.get(IDS[a], 0.0) + bias.get(IDS[b], 0.0) + rng.normal(0.0, noise)
            d += (links or {}).get((IDS[a], IDS[b]), 0.0)
            ranges[(IDS[a], IDS[b])] = d
    return FrameEvidence({}, {}, {}, SIGMA, ranges)


def _run(detector, schedule, frames, start=0, seed=0, links=None, noise=SIGMA):
    """Feed ``frames`` frames; ``schedule(k)`` gives the node biases of frame k (``links(k)`` the link
    biases). Returns the alarm sets."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(start, start + frames):
        evidence = _range_evidence(k * PERIOD, schedule(k), rng, links(k) if links else None, noise)
        out.append(set(detector.update(k * PERIOD, evidence).alarmed))
    return out


def test_step_on_all_links_of_a_node_should_alarm_it_at_once_and_release_it_after_the_step_back():
    detector = EvidenceDetector()
    alarms = _run(detector, lambda k: {"3": 0.3} if 30 <= k < 70 else {}, 100)
    onset = next(k for k, a in enumerate(alarms) if "3" in a)
    assert 30 <= onset <= 31
    assert all(a == {"3"} for a in alarms[onset:70])
    release = next(k for k in range(70, 100) if "3" not in alarms[k])
    assert release <= 71
    assert not any(alarms[release:]) and not any(alarms[:30])


def test_detectors_handed_the_same_frames_should_compute_each_once_and_let_past_states_go():
    # Agents of one process share their frame evidence: the second detector in the same state takes the
    # first one's result from the frame's memo. Each state keeps its last frames' evidence; held strongly
    # by those frames' memos, every state since the first stayed alive (an agent grew 1.6 MB a second).
    first, second = EvidenceDetector(), EvidenceDetector()
    rng = np.random.default_rng(0)
    early = None
    for k in range(60):
        evidence = _range_evidence(k * PERIOD, {"3": 0.5} if k >= 30 else {}, rng)
        out = first.update(k * PERIOD, evidence)
        assert second.update(k * PERIOD, evidence) is out
        assert second._state is first._state
        if k == 1:
            early = weakref.ref(first._state)
    assert "3" in out.alarmed
    gc.collect()
    assert early is not None and early() is None


def test_tracked_bias_should_grow_to_the_full_step_while_the_alarm_settles():
    detector = EvidenceDetector()
    _run(detector, lambda k: {"4": 0.5} if k >= 25 else {}, 40)
    assert detector.bias("4") == pytest.approx(0.5, abs=0.05)


def test_a_step_the_other_way_beyond_twice_the_bias_while_the_alarm_settles_should_be_tracked():
    # Alarmed on -0.3 m; two frames later the node's links read +0.7 m against the frames before the alarm
    # (a fault that changed sign, or a real fault just after a step alarmed on a bend): still faulty, with
    # that bias, not an end
    detector = EvidenceDetector()
    alarms = _run(detector, lambda k: {"4": -0.3} if 25 <= k < 27 else ({"4": 0.7} if k >= 27 else {}), 45)
    assert all(a == {"4"} for a in alarms[26:])
    assert detector.bias("4") == pytest.approx(0.7, abs=0.05)


@pytest.mark.slow
@pytest.mark.parametrize("size", [0.6, 1.0, 2.0, 3.0, -0.6, -1.0, -3.0])
def test_the_end_of_a_fault_should_end_it_and_open_no_new_one(size):
    # faults of 4 s with gaps of 3 s, sizes well above the step threshold up to 3 m, of either sign
    detector = EvidenceDetector()
    faulty = lambda k: 30 <= k < 70 or 100 <= k < 140  # noqa: E731
    alarms = _run(detector, lambda k: {"5": size} if faulty(k) else {}, 180, seed=1)
    for k, a in enumerate(alarms):
        if faulty(k) and (k - 30) % 70 >= 5:
            assert a == {"5"}, (size, k)
        if not faulty(k) and k not in (70, 71, 140, 141):
            assert not a, (size, k)


def test_a_step_back_of_an_unseen_fault_should_open_no_fault():
    # 0.2 m on 6 links is short of the threshold: the fault starts unseen; its end, 0.35 m back (the
    # fault grew meanwhile, as a timer drifting), crosses the threshold and must not open a fault.
    detector = EvidenceDetector()
    schedule = lambda k: {"2": 0.2} if 30 <= k < 50 else ({"2": 0.35} if 50 <= k < 70 else {})  # noqa: E731
    alarms = _run(detector, schedule, 100, seed=2)
    assert not any(alarms[70:])


def test_step_below_the_threshold_should_not_alarm_and_a_small_step_back_should_not_release():
    detector = EvidenceDetector()
    assert not any(_run(detector, lambda k: {"2": 0.05} if k >= 25 else {}, 50))
    # Alarmed at 0.6 m; dropping to 0.45 m is a step back of a quarter of the bias: still alarmed.
    detector = EvidenceDetector()
    alarms = _run(detector, lambda k: {"2": 0.6} if 25 <= k < 50 else ({"2": 0.45} if k >= 50 else {}), 70)
    assert all("2" in a for a in alarms[30:])


def test_steps_on_a_few_links_or_by_different_amounts_should_alarm_no_node():
    # NLOS coming and going link by link, and a robot behind an obstacle: most of node 6's links step up
    # together, each by its own amount (0.1-0.9 m).
    pairs = [("1", "6"), ("2", "6"), ("3", "6"), ("4", "6"), ("5", "6")]
    amounts = dict(zip(pairs, [0.1, 0.9, 0.5, 0.2, 0.7], strict=True))

    def blocked(k):
        if 30 <= k < 60:
            return amounts
        return {("1", "6"): 0.5, ("3", "6"): 0.4} if 80 <= k < 110 else {}

    assert not any(_run(EvidenceDetector(), lambda k: {}, 130, seed=3, links=blocked))


def test_noise_should_be_measured_not_taken_from_the_frame():
    # The ranges are twice as noisy as the evidence says: no node is alarmed in a fault-free run, and a
    # 0.6 m step is still found.
    detector = EvidenceDetector()
    assert not any(_run(detector, lambda k: {}, 150, seed=4, noise=2 * SIGMA))
    alarms = _run(detector, lambda k: {"4": 0.6} if k >= 170 else {}, 30, start=150, seed=5, noise=2 * SIGMA)
    assert not any(alarms[:20]) and all(a == {"4"} for a in alarms[21:])


def test_gap_should_clear_the_range_histories_so_no_step_spans_it():
    detector = EvidenceDetector()
    assert not any(_run(detector, lambda k: {}, 20))
    # After a gap of 2 s the node is biased from the first frame on: no history, so no step to see.
    alarms = _run(detector, lambda k: {"5": 0.8}, 20, start=40)
    assert not any(alarms)
    # Without the gap the same change is a step.
    detector = EvidenceDetector()
    assert any(_run(detector, lambda k: {"5": 0.8} if k >= 20 else {}, 40))


def test_two_nodes_stepping_together_should_both_be_alarmed_up_to_the_redundancy_limit():
    detector = EvidenceDetector()
    alarms = _run(detector, lambda k: {"2": 0.5, "6": 0.7} if k >= 20 else {}, 30)
    assert alarms[-1] == {"2", "6"}
    assert max_alarms(7) == 2 and max_alarms(8) == 2 and max_alarms(10) == 3 and max_alarms(5) == 0
    detector = EvidenceDetector()
    alarms = _run(detector, lambda k: {"2": 0.5, "6": 0.7, "7": 0.9} if k >= 20 else {}, 30)
    assert 1 <= len(alarms[-1]) <= 2  # more faults than the limit: never more alarms than it allows


def test_time_going_back_should_be_an_error():
    detector = EvidenceDetector()
    detector.update(1.0, _range_evidence(1.0, {}, np.random.default_rng(0)))
    with pytest.raises(EstimationError, match="time went back"):
        detector.update(0.5, _range_evidence(0.5, {}, np.random.default_rng(0)))


def test_config_should_reject_bad_values():
    with pytest.raises(EstimationError, match="level_windows"):
        EvidenceConfig(level_windows=(0, 2))
    with pytest.raises(EstimationError, match="step_threshold"):
        EvidenceConfig(step_threshold=-1.0)
    with pytest.raises(EstimationError, match="step_min_history"):
        EvidenceConfig(step_min_history=13)


# ----------------------------------------------------------------------------- levels: robust placements


def _window(bias: float, nlos: dict[int, float], frames: int = 12, seed: int = 0):
    """Level-candidate frames of node "0" among 7 others on a circle, moving a little: its newest single
    measurements with a common ``bias`` and NLOS biases on some links (``nlos``: peer index -> bias)."""
    rng = np.random.default_rng(seed)
    anchors = {str(k): 4.0 * np.array([np.cos(k), np.sin(k)]) for k in range(1, 8)}
    out = []
    for f in range(frames):
        here = np.array([0.3, -0.2]) + 0.02 * f
        latest = {}
        for k, a in anchors.items():
            d = float(np.linalg.norm(here - a)) + bias + nlos.get(int(k), 0.0) + rng.normal(0.0, SIGMA)
            latest[("0", k)] = (f * PERIOD, d)
        ev = FrameEvidence({}, {}, {}, SIGMA, {key: v for key, (_, v) in latest.items()}, latest)
        ev = replace(ev, positions={"0": here + rng.normal(0.0, 0.05, 2), **anchors})
        out.append(_Apart("0", ev, anchors))
    return out


def test_a_common_bias_on_all_links_should_be_told_from_nlos_on_some_of_them():
    bias = _common_bias(_window(0.5, {}), "0", 0.4, SIGMA, 2, 0.0, 0.9)
    assert bias == pytest.approx(0.5, abs=0.05)
    # the same with NLOS on one of the faulty node's links
    assert _common_bias(_window(0.5, {2: 0.6}), "0", 0.4, SIGMA, 2, 0.0, 0.9) is not None
    # NLOS on three links by different amounts, no node fault: no common bias
    assert _common_bias(_window(0.0, {1: 0.3, 3: 0.8, 6: 0.45}), "0", 0.3, SIGMA, 2, 0.0, 0.9) is None


def test_a_common_bias_that_nlos_cannot_give_should_need_fewer_of_the_frames():
    # 8 of 10 frames with the bias on every link, 2 with NLOS on three of its links as well (more than the
    # two a node fault may have): short of the 0.9 asked of a bias that a robot blocked on all its links
    # could show, enough for a negative one or one beyond 0.5 m
    for bias, found in ((-0.6, True), (1.0, True), (0.3, False)):
        frames = _window(bias, {}, frames=8) + _window(bias, {1: 1.0, 3: 1.2, 5: 0.9}, frames=2, seed=1)
        got = _common_bias(frames, "0", bias, SIGMA, 2, 0.0, 0.9)
        assert (got is not None) == found, bias
        # with the bias in every frame, each is one
        assert _common_bias(_window(bias, {}, frames=10), "0", bias, SIGMA, 2, 0.0, 0.9) is not None


@pytest.mark.parametrize(("bias", "found"), [(-0.8, True), (0.8, False)])
def test_a_node_of_four_usable_links_should_have_a_common_bias_only_if_it_is_negative(bias, found):
    # A negative bias makes a node's short links negative, and refused: it keeps only its long ones (here
    # 4 of 7, the other three left out). Four links with a positive bias are a node whose others are in
    # NLOS, and one bias on the rest is no better explanation than NLOS on two of them.
    gone = frozenset({"1", "2", "3"})
    got = _common_bias(_window(bias, {}), "0", 0.5 * bias, SIGMA, 2, 0.0, 0.9, gone)
    assert (got is not None) is found
    if found:
        assert got == pytest.approx(bias, abs=0.05)


def test_a_robot_in_nlos_on_most_of_its_links_should_read_long_on_more_than_a_fault_may_leave():
    # the rival a level alarm is checked against: NLOS on four of seven links, against one link long (a
    # node whose link to a faulty neighbour reads its bias)
    assert _long_links(_window(0.0, {1: 0.6, 3: 0.8, 5: 0.7, 6: 0.5}), "0", SIGMA, 0.0) >= 3
    assert _long_links(_window(0.0, {2: 0.6}), "0", SIGMA, 0.0) <= 1
    # links already marked as in NLOS are not counted again
    assert _long_links(_window(0.0, {1: 0.6, 3: 0.8}), "0", SIGMA, 0.0, frozenset({"1", "3"})) == 0


def test_nlos_on_many_of_a_big_swarms_links_should_make_no_common_bias():
    # 15 peers, 7 of them in NLOS at about the narrow gamma model's 0.33 m: with NLOS allowed on two links
    # only, a common bias of +0.15 m explains this node better than NLOS does
    rng = np.random.default_rng(0)
    anchors = {str(k): 6.0 * np.array([np.cos(0.4 * k), np.sin(0.4 * k)]) for k in range(1, 16)}
    nlos = {
        str(k): 0.33 + 0.07 * rng.standard_normal() for k in rng.choice(np.arange(1, 16), 7, replace=False)
    }
    frames = []
    for f in range(12):
        here = np.array([0.3, -0.2]) + 0.02 * f
        latest = {}
        for k, a in anchors.items():
            d = float(np.linalg.norm(here - a)) + nlos.get(k, 0.0) + rng.normal(0.0, SIGMA)
            latest[("0", k)] = (f * PERIOD, d)
        ev = FrameEvidence({}, {}, {}, SIGMA, {key: v for key, (_, v) in latest.items()}, latest)
        frames.append(_Apart("0", replace(ev, positions={"0": here, **anchors}), anchors))
    assert _common_bias(frames, "0", 0.1, SIGMA, 2, 0.0, 0.9) is None


def test_a_link_reading_short_against_a_bent_neighbour_should_cost_one_nlos_parameter():
    # one link 10 sigma short (its other end placed too far by NLOS on its own links), the rest noise
    z = np.array([[0.5, -0.3, 0.2, -10.0, 0.1, 0.4, -0.2]])
    present = np.ones(z.shape, bool)
    plain = _frame_costs(z, present, 2)
    assert plain[0] == pytest.approx(float((z * z).sum()))  # NLOS only lengthens: no saving
    bent = _frame_costs(z, present, 2, short=True)
    assert bent[0] == pytest.approx(float((z * z).sum()) - 100.0 + 2.0)
    # none may be taken as NLOS: the short link costs what it costs
    assert _frame_costs(z, present, 0, short=True)[0] == pytest.approx(plain[0])
    # a long one and the short one together, with two allowed
    z2 = z.copy()
    z2[0, 0] = 6.0
    both = _frame_costs(z2, present, 2, short=True)
    assert both[0] == pytest.approx(float((z2 * z2).sum()) - 36.0 - 100.0 + 4.0)


def test_a_large_step_back_spread_over_its_links_should_still_release():
    # a -3 m fault ending: its links step back by 2.65 m, spread by 0.61 m (6 noise units) where the fault
    # had clipped short ranges; an onset that uneven is no node's step, a step back of that size still is
    back = _Step(z=54.0, size=2.65, spread=6.1, spread_m=0.61, links=7, median=2.66)
    assert _shared(back, EvidenceConfig(), onset=False)
    assert not _shared(back, EvidenceConfig())
    # spread by half of its size, it is none either way
    assert not _shared(replace(back, spread=13.0, spread_m=1.3), EvidenceConfig(), onset=False)


def _measurements(*times: float) -> frozenset:
    """Seven links' newest measurements, the k-th link's at ``times[k]`` (the last time for the rest)."""
    links = [("1", str(k)) for k in range(2, 9)]
    return frozenset((link, times[min(k, len(times) - 1)]) for k, link in enumerate(links))


def test_a_step_short_of_the_threshold_seen_in_two_frames_should_reach_it_jointly():
    # a 0.3 m onset at 7 cm of noise: z 5.74 and 5.60 in its two frames, each short of 6; the innovations
    # share their prediction's error (variance factor 1.47: rho 0.32), jointly z 6.9
    cfg = EvidenceConfig()
    first = _Faint(4.61, 0.304, 5.74, 1.47, _measurements(4.55))
    now = _Faint(4.71, 0.302, 5.60, 1.47, _measurements(4.66))
    joint = _step_seen_twice(first, now, cfg)
    assert joint == pytest.approx((5.74 + 5.60) / np.sqrt(2.0 * (1.0 + 0.47 / 1.47)))
    assert joint > SEEN_TWICE_Z
    # not the same step: a frame too late, the other sign, or a size that differs by more than half
    assert _step_seen_twice(first, replace(now, t=4.91), cfg) is None
    assert _step_seen_twice(first, replace(now, z=-5.60, size=-0.302), cfg) is None
    assert _step_seen_twice(first, replace(now, size=0.14), cfg) is None
    assert _step_seen_twice(None, now, cfg) is None
    # z 4.98 and 4.46 (0.27 and 0.24 m) on fresh measurements in both: jointly 5.8
    second = _step_seen_twice(
        _Faint(24.0, 0.268, 4.98, 1.44, _measurements(23.95)),
        _Faint(24.1, 0.241, 4.46, 1.43, _measurements(24.05)),
        cfg,
    )
    assert second == pytest.approx((4.98 + 4.46) / np.sqrt(2.0 * (1.0 + 0.44 / 1.44)))
    assert cfg.step_threshold > second > SEEN_TWICE_Z


def test_a_step_seen_twice_on_the_same_measurements_should_count_them_once():
    # links ranged at 2-5 Hz: the second frame's innovations are mostly the first's again
    cfg = EvidenceConfig()
    first = _Faint(5.3, 0.30, 5.2, 1.45, _measurements(5.25))
    all_again = _Faint(5.4, 0.30, 5.2, 1.45, _measurements(5.25))
    assert _step_seen_twice(first, all_again, cfg) is None  # no more than one frame's z: 5.2
    # two of seven measured again: the means share five of seven measurements
    some_again = _Faint(5.4, 0.29, 5.0, 1.45, _measurements(5.35, 5.33, 5.25))
    shared = 5 / 7
    rho = shared + (1.0 - shared) * 0.45 / 1.45
    assert _step_seen_twice(first, replace(some_again, z=6.0), cfg) == pytest.approx(
        (5.2 + 6.0) / np.sqrt(2.0 * (1.0 + rho))
    )
    assert _step_seen_twice(first, some_again, cfg) is None  # (5.2 + 5.0) / 1.89 = 5.4
    # the same z on fresh measurements reach it
    assert _step_seen_twice(first, replace(some_again, measured=_measurements(5.35)), cfg) > SEEN_TWICE_Z


def test_a_bias_a_blocked_robot_reads_should_need_a_longer_window():
    cfg = EvidenceConfig()
    assert _least_window(0.30, cfg) == BLOCKED_WINDOW * cfg.level_persistence
    assert _least_window(BLOCKED_NLOS_M, cfg) == BLOCKED_WINDOW * cfg.level_persistence
    # beyond what NLOS gives a blocked robot, or negative (NLOS only lengthens ranges): the usual window
    for bias in (0.6, -0.3, 0.0):
        assert _least_window(bias, cfg) == cfg.level_persistence


def test_a_small_onset_short_of_the_threshold_in_each_of_two_frames_should_be_alarmed_jointly():
    # node 4 +0.3 m from 17.3 s to 24.6 s, NLOS on its own links as well: its onset reads short of the
    # threshold in its two frames and jointly beyond 5.5; unseen, geometry hid the rest of the fault
    numbers = run_repetition("plain/N8/+0.3m/mid/moving/nlos-exp+faulty/off0", 0)
    assert numbers.onset_latencies[0] <= 3.0
    assert numbers.right_observable >= 0.6 * numbers.observable_frames > 0
    assert numbers.false_exclusions == 0 and numbers.wrong == 0


def test_a_step_carried_by_two_links_should_not_be_a_shared_onset():
    # node 5's links: two NLOS episodes end together (-1.1 m and -2.0 m), the other five barely move; the
    # trimmed mean (-0.31 m) is carried by them and the median (-0.09 m) is not
    carried = _Step(z=10.0, size=-0.31, spread=0.9, spread_m=0.084, links=7, median=-0.094)
    assert not _shared(carried, EvidenceConfig())
    # the same links as a step back of an alarmed node: uneven steps release (NLOS may come and go)
    assert _shared(carried, EvidenceConfig(), onset=False)
    # a step of every link
    assert _shared(replace(carried, median=-0.3), EvidenceConfig())


def test_robust_placement_should_not_be_pulled_by_two_large_nlos_errors():
    frames = _window(0.0, {2: 1.2, 4: 0.9}, frames=3, seed=1)
    anchors = np.array([[frames[0].others[str(k)] for k in range(1, 8)]] * 3)
    measured = np.array([[f.evidence.latest[("0", str(k))][1] for k in range(1, 8)] for f in frames])
    residuals, _ = _place_frames(measured, anchors, np.ones(measured.shape, bool), 0.0, SIGMA)
    clean = np.delete(residuals, [1, 3], axis=1)
    assert np.abs(clean).max() < 4 * SIGMA
    assert (residuals[:, 1] > 0.9).all() and (residuals[:, 3] > 0.6).all()


# ------------------------------------------------------------------------------------- simulated runs


@pytest.mark.slow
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


@pytest.mark.slow
def test_accumulated_evidence_should_not_exclude_the_nlos_node_of_a_nominal_run():
    scenario = replace(get_scenario("nominal-nlos"), duration_s=15.0)
    result = simulate(scenario, 1)
    frames = replay_result(result, frame_config("temporal"))
    assert sum(NLOS_NODE in f.excluded for f in frames) == 0
    assert any(NLOS_NODE in link for f in frames for link in f.links)


@pytest.mark.slow
def test_a_fault_present_from_the_first_frame_should_be_found_by_its_level():
    # A node inside the swarm reads 0.8 m long from the start: no step to see, but its level (the noise
    # estimated, as replay does by default).
    plan = FaultPlan(bias_m=(0.8, 0.8), starts_faulty=True, fault_s=(60.0, 60.0), placement=Placement.INSIDE)
    result = simulate(replace(get_scenario("nominal"), duration_s=8.0, fault_plan=plan), 3)
    (node,) = result.label_rows()[0][1]
    config = frame_config("temporal")
    frames = replay_result(result, replace(config, estimator=replace(config.estimator, sigma=None)))
    assert np.mean([f.excluded == (node,) for f in frames if f.t >= 3.0]) > 0.95
    assert not any(set(f.excluded) - {node} for f in frames)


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


@pytest.mark.slow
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


@pytest.mark.slow
def test_faults_of_every_size_should_end_in_a_simulated_run():
    # 2 m and 3 m reply-timing faults on a moving node, 4 s on and 3 s off: every fault frame right, no
    # exclusion once a fault has ended (the frames that straddle a change left out).
    scenario = sweep_scenario(2.0, "6", 16.0)
    faults = (
        ReplyTimingFault("6", 2.0, start_s=2.0, end_s=6.0),
        ReplyTimingFault("6", -3.0, start_s=9.0, end_s=13.0),
    )
    result = simulate(replace(scenario, faults=faults), 4)
    frames = replay_result(result, frame_config("temporal"))
    for f in frames:
        t = f.t - PERIOD / 2
        if any(abs(t - c) < 0.15 for c in (2.0, 6.0, 9.0, 13.0)):
            continue
        expected = ("6",) if 2.0 < t < 6.0 or 9.0 < t < 13.0 else ()
        assert f.excluded == expected, f.t


def test_a_step_that_a_frame_splits_should_alarm_when_the_next_frame_sees_it_whole():
    # A frame taken in mid-round holds a third of the step (short of the threshold, a weak step); the next
    # frame holds all of it, against histories from before it: the node is alarmed then.
    detector = EvidenceDetector()
    schedule = lambda k: {"4": 0.2} if k == 30 else ({"4": 0.6} if k > 30 else {})  # noqa: E731
    alarms = _run(detector, schedule, 50, seed=4)
    assert not any(alarms[:30])
    onset = next(k for k, a in enumerate(alarms) if "4" in a)
    assert onset <= 32
    assert all(a == {"4"} for a in alarms[onset:])


@pytest.mark.parametrize(
    ("tests", "size", "ends"),
    [
        # three exact refits beyond the threshold saw +0.9 m: a step of -0.95 m ends it
        (((1.0, 1, 1, 0.9, 9.0), (1.1, 1, 1, 0.95, 9.5), (1.2, 1, 1, 0.85, 8.5)), -0.95, True),
        # the same step the other way is no end
        (((1.0, 1, 1, 0.9, 9.0), (1.1, 1, 1, 0.95, 9.5), (1.2, 1, 1, 0.85, 8.5)), 0.95, False),
        # a step of a third of the bias seen does not cancel it
        (((1.0, 1, 1, 0.9, 9.0), (1.1, 1, 1, 0.95, 9.5), (1.2, 1, 1, 0.85, 8.5)), -0.3, False),
        # levels persistently beyond the threshold at -0.58 m, lagging a ramp that reached -1 m: its end, a
        # step of +1.05 m, ends it ...
        (tuple((1.0 + 0.1 * k, 0, -1, -0.58, 8.0) for k in range(6)), 1.05, True),
        # ... but a step of 3 m is more than that level lags by
        (tuple((1.0 + 0.1 * k, 0, -1, -0.58, 8.0) for k in range(6)), 3.0, False),
        # levels within the threshold, all on one side with about one bias (a node at the edge)
        (tuple((1.0 + 0.1 * k, 0, 0, 0.8 + 0.02 * k, 3.5) for k in range(5)), -0.85, True),
        # ... but not when one of them is on the other side
        (tuple((1.0 + 0.1 * k, 0, 0, 0.8 if k else -0.1, 3.5) for k in range(5)), -0.85, False),
        # ... nor from fewer than the persistence asks for
        (tuple((1.0 + 0.1 * k, 0, 0, 0.8, 3.5) for k in range(4)), -0.85, False),
        # ... nor when they are noise (a node of little information whose estimates wander by a metre)
        (tuple((1.0 + 0.1 * k, 0, 0, 0.8 + 0.02 * k, 0.7) for k in range(5)), -0.85, False),
        # exact refits within the threshold, steady at +1.6 m and well beyond noise: a drift that grew
        # unseen, ended by a step of -0.97 m
        (tuple((1.0 + 0.1 * k, 1, 0, 1.6, 5.0) for k in range(4)), -0.97, True),
        # ... but exact refits of a node of little information, at about noise, end nothing
        (tuple((1.0 + 0.1 * k, 1, 0, 0.9, 2.0) for k in range(4)), -0.58, False),
        # steady linearised levels at +0.8 m lag a fault of +0.35 m; the exact refits saw it: a step of
        # -0.33 m ends it
        (
            tuple((1.0 + 0.1 * k, 0, 0, 0.8, 4.3) for k in range(5))
            + tuple((1.05 + 0.1 * k, 1, 0, 0.4, 2.9) for k in range(4)),
            -0.33,
            True,
        ),
        # no test: no end
        ((), -0.5, False),
    ],
)
def test_a_step_should_end_a_bias_the_recent_level_tests_saw(tests, size, ends):
    assert _cancels_level(tests, size, EvidenceConfig()) is ends


@pytest.mark.parametrize(
    ("alarm", "placed", "bend"),
    [
        # a robot turning at the edge: its step grew from 0.15 to 0.34 m while it settled, and the frame's
        # placement of it reads -0.04 m
        (_Alarm(0.34, 2.2, 0.34, onset=0.145), -0.04, True),
        # ... or +0.08 m, a quarter of it
        (_Alarm(0.34, 2.2, 0.34, onset=0.145), 0.08, True),
        # a fault's step a frame in mid-round saw a third of: the rest of it comes at the next round
        (_Alarm(1.05, 7.7, 1.05, onset=0.35), 0.95, False),
        # a fault's step that grew as a first frame's partial step does
        (_Alarm(0.39, 4.7, 0.39, onset=0.30), 0.0, False),
        # confirmed already, or a level alarm: no bend
        (_Alarm(0.34, 2.2, 0.34, support=3.0, onset=0.145), -0.04, False),
        (_Alarm(0.34, 2.2, 0.34, level=True), -0.04, False),
    ],
)
def test_a_step_alarm_whose_step_keeps_growing_unseen_by_geometry_should_be_a_bend(alarm, placed, bend):
    ev = AlarmedEvidence(bias=placed, information=0.4, position=np.zeros(2))
    assert _grew(alarm, ev, EvidenceConfig()) is bend


FAINT = _Faint(10.0, -0.17, -4.5, 1.5, frozenset())
"""A step of -0.17 m at 10 s, short of the threshold (:attr:`_State.weak`)."""


def _tests(kind: int, bias: float, z: float, count: int = 6, t0: float = 10.5) -> tuple:
    return tuple((t0 + 0.1 * k, kind, 0, bias + 0.005 * (k % 2), z) for k in range(count))


@pytest.mark.parametrize(
    ("tests", "refuted"),
    [
        # both kinds of test at about no bias, to within 0.04 m: the step started no fault
        (_tests(0, -0.01, 0.3) + _tests(1, 0.02, 0.5), True),
        # ... nor with one kind alone
        (_tests(1, 0.02, 0.5), True),
        # linearised levels at -0.09 m (a position took up part of the bias), exact refits at -0.22 m:
        # a fault the exact refits saw
        (_tests(0, -0.09, 2.5) + _tests(1, -0.22, 2.0, count=2), False),
        # at about no bias but uncertain by 0.2 m (a node at the edge): nothing refuted
        (_tests(0, 0.02, 0.1) + _tests(1, 0.01, 0.05), False),
        # at half the step on its side: a fault's bias
        (_tests(1, -0.09, 4.0), False),
        # fewer tests than the persistence asks for
        (_tests(1, 0.0, 0.2, count=4), False),
        # tests from before the step say nothing of it
        (_tests(1, 0.0, 0.2, t0=8.5), False),
    ],
)
def test_a_step_short_of_the_threshold_should_be_refuted_by_levels_without_its_bias(tests, refuted):
    assert _refuted(FAINT, tests, EvidenceConfig()) is refuted


def _levels_since(t0: float, biases: list[float]) -> tuple[tuple[float, int, int, float, float], ...]:
    """Linearised level tests within the threshold, one per frame from ``t0`` on, with these biases."""
    return tuple((t0 + PERIOD * (k + 1), 0, 0, b, 1.5) for k, b in enumerate(biases))


@pytest.mark.parametrize(
    ("end", "size", "tests", "ends"),
    [
        # a +0.58 m onset taken for an end; the node's levels stood at about +0.5 m since: its step back
        # ends that fault
        ((30.8, 0.58), -0.63, _levels_since(33.8, [0.55, 0.5, 0.6, 0.45, 0.5]), True),
        # a true end (-3 m); the node's levels near zero since: the fault's recurrence opens a fault
        ((25.4, -3.0), 3.0, _levels_since(28.5, [0.05, -0.1, 0.0, 0.1, -0.05]), False),
        # no level test since (the node could not be placed): nothing says the end was an onset
        ((25.4, -3.0), 3.0, (), False),
        # a step that does not cancel the remembered one
        ((30.8, 0.58), -0.2, _levels_since(33.8, [0.55, 0.5, 0.6]), False),
        # levels of the other sign
        ((30.8, 0.58), -0.6, _levels_since(33.8, [-0.5, -0.4, -0.6]), False),
        # tests before the remembered step do not count
        ((30.8, 0.58), -0.6, _levels_since(29.0, [0.5, 0.5, 0.5]), False),
        (None, -0.6, _levels_since(33.8, [0.5, 0.5, 0.5]), False),
    ],
)
def test_a_step_back_should_end_a_fault_whose_onset_was_taken_for_an_end(end, size, tests, ends):
    assert _onset_after_all(end, size, tests) is ends


@pytest.mark.parametrize(
    ("innovations", "size"),
    [
        # a robot behind an obstacle (the blocked robot of `firmware` N = 10, two faults, run 1, at 16.2 s):
        # seven links a little long, two by a metre; the step of its links is the seven's (a fifth trimmed
        # off each end leaves one of the two in, and took it for a step of +0.23 m)
        ([0.087, 1.33, 0.12, 0.099, 0.174, 0.19, 0.859, 0.081, -0.039], 0.125),
        # a node fault of 0.5 m with one link in NLOS as well: the step is the fault
        ([0.5, 0.43, 0.55, 1.4, 0.52, 0.47, 0.5, 0.58, 0.45], 0.51),
    ],
)
def test_a_step_should_be_that_of_the_links_that_step_together(innovations, size):
    keys = tuple(("5", str(k)) for k in range(6, len(innovations) + 6))
    links = _Links(keys, {key: i for i, key in enumerate(keys)})
    innov = _Innovations(np.arange(len(keys)), np.array(innovations), np.full(len(keys), 1.48))
    step = _node_steps(links, innov, {"5": len(keys)}, 0.074, EvidenceConfig())["5"]
    assert step.size == pytest.approx(size, abs=0.01)


@pytest.mark.parametrize(("node_z", "marked"), [(5.7, False), (2.0, True)])
def test_a_link_stepping_with_its_node_should_not_be_marked_as_nlos(node_z, marked):
    # node 8's 0.3 m onset at 5.7 standard errors, short of the onset threshold (6): its link to node 3
    # steps 0.38 m (4.5 noise units), beyond the link step (4), with the others; it is no NLOS of its own.
    # With no step of node 8 (z 2), the same link stepping alone is marked
    keys = tuple(("8", str(k)) for k in range(1, 8))
    links = _Links(keys, {key: i for i, key in enumerate(keys)})
    values = np.array([0.38, 0.3, 0.28, 0.31, 0.27, 0.29, 0.3])
    innov = _Innovations(np.arange(7), values, np.ones(7))
    step = _Step(z=node_z, size=0.3, spread=0.5, spread_m=0.05, links=7, median=0.3)
    cfg = EvidenceConfig()
    marks = _marked_links({}, links, innov, {"8": step}, 0.085, 5.0, cfg)
    assert (("8", "1") in marks) is marked
    assert all(key == ("8", "1") for key in marks)


@pytest.mark.parametrize(
    ("node_at", "motion", "noise", "moved"),
    [
        # node 8 at the edge, its peers all to its west, slowing down: its ranges change by the projection
        # of one displacement, nearly but not quite the same on every link, and by more than noise spreads
        # one step of all of them
        ((12.0, 0.5), True, 0.01, True),
        # the same change of motion where noise is larger: one step of all the links, as noise spreads it,
        # is a step of the node whatever else fits it (a true fault at the edge would otherwise never alarm)
        ((12.0, 0.5), True, 0.05, False),
        # the same node, every link stepping by the same -0.17 m: one bias explains it as well, for one
        # parameter less
        ((12.0, 0.5), False, 0.01, False),
        # node 8 amid its peers, a uniform step: no displacement moves all its ranges one way
        ((0.5, 0.3), False, 0.01, False),
    ],
)
def test_a_change_of_motion_should_explain_a_step_only_where_it_fits_better(node_at, motion, noise, moved):
    rng = np.random.default_rng(3)
    west = [(-3, -2), (-2, 2), (3, -1), (2, 3), (0, -4), (-4, 0), (1, 2)]
    peers = {str(k): np.array(p) for k, p in enumerate(west, 1)}
    positions = {**peers, "8": np.array(node_at)}
    keys = tuple(("8", k) for k in peers)
    links = _Links(keys, {key: i for i, key in enumerate(keys)})
    units = np.array([(positions["8"] - p) / np.linalg.norm(positions["8"] - p) for p in peers.values()])
    step = units @ np.array([-0.17, 0.12]) if motion else np.full(len(keys), -0.17)
    values = step + 0.005 * rng.standard_normal(len(keys))
    innov = _Innovations(np.arange(len(keys)), values, np.ones(len(keys)))
    assert _moved(links, innov, "8", positions, noise, set()) is moved
    # without the links to four of its peers, too few are left to tell
    assert not _moved(links, innov, "8", positions, noise, {"1", "2", "5", "6"})


def _histories(ranges_at, times):
    """Link histories of node 8 to seven peers, measured at ``times``: ``ranges_at(t)`` (7,) each."""
    keys = tuple(("8", str(k)) for k in range(1, 8))
    t = np.tile(np.asarray(times, float), (len(keys), 1))
    v = np.array([ranges_at(x) for x in times]).T
    return _Links(keys, {key: i for i, key in enumerate(keys)}, t, v)


@pytest.mark.parametrize(
    ("course", "bent"),
    [
        # node 8 at the edge, all its peers on one side, bounces off the wall 0.55 s before its newest
        # ranges: the lines fitted across the bounce predict every range too long, a shared step of the
        # node's; its histories changed slope at one time, and did not jump
        ("bounce", True),
        # a bias of +0.15 m on the newest ranges of a node driving straight: with one measurement after it,
        # a jump fits as well as a change of slope, and the step stands
        ("step", False),
        # the same bias from 1.72 s, three measurements of each link after it: a jump of every range
        ("early-step", False),
    ],
)
def test_a_bend_of_a_nodes_link_histories_should_tell_a_turn_from_a_bias(course, bent):
    rng = np.random.default_rng(5)
    noise = 0.03
    start = rng.uniform(3.0, 6.0, 7)
    onset = {"step": 2.0, "early-step": 1.72}.get(course, np.inf)

    def ranges_at(t):
        if course == "bounce":
            along = 0.25 * t if t <= 1.45 else 0.25 * 1.45 - 0.25 * (t - 1.45)
        else:
            along = 0.25 * t + (0.15 if t >= onset else 0.0)
        return start + along + noise * rng.standard_normal(7)

    links = _histories(ranges_at, np.round(np.arange(0.0, 2.001, 0.1), 3))
    cfg = EvidenceConfig()
    t = 2.05
    innov = _innovations(links, np.arange(7), np.full(7, t - cfg.step_lag_s), t, cfg, noise)
    size = float(np.median(innov.innovation))
    assert len(innov.rows) >= 6
    assert size > 0.05 if course != "bounce" else size < -0.05  # a step of the node's, as its history sees it
    assert _bent(links, "8", t, noise, set()) is bent
    # a link whose history restarted 0.35 s ago (4 measurements) is left out; the others still tell
    short_t, short_v = links.t.copy(), links.v.copy()
    short_t[6, :-4] = np.nan
    short_v[6, :-4] = np.nan
    assert _bent(replace(links, t=short_t, v=short_v), "8", t, noise, set()) is bent
    # without its links to four of its peers, too few are left to tell
    assert not _bent(links, "8", t, noise, {"1", "2", "3", "4"})


@pytest.mark.slow
def test_the_end_of_a_ramp_that_grew_unseen_should_open_no_fault():
    # drifting faults grow over 5 s and end at once; seed 1's four ends were each taken for a new fault of
    # the other sign before the step was judged against the levels the node had shown
    result = simulate(get_scenario("drifting"), 1)
    frames = replay_result(result, default_frame_config())
    faulty = {round(t, 1): f for t, f in zip(result.round_times.tolist(), result.faulty, strict=True)}
    wrong = [f.t for f in frames if set(f.excluded) - faulty.get(round(f.t - PERIOD, 1), frozenset())]
    assert not wrong


@pytest.mark.slow
def test_two_nodes_stepping_at_once_should_not_step_a_third_one():
    # two-faults, seed 0: nodes 4 and 7 start at 42.7 s together; every other node has a link to each of
    # them, and node 10 was alarmed with them for 3 s when its step kept those two links
    result = simulate(get_scenario("two-faults"), 0)
    frames = replay_result(result, default_frame_config())
    faulty = {round(t, 1): f for t, f in zip(result.round_times.tolist(), result.faulty, strict=True)}
    both = [f for f in frames if faulty.get(round(f.t - PERIOD, 1)) == frozenset({"4", "7"})]
    assert both and all(set(f.excluded) <= {"4", "7"} for f in both)
    assert sum(1 for f in both if set(f.excluded) == {"4", "7"}) >= 0.9 * len(both)


def test_a_step_back_short_of_the_onset_threshold_should_still_release():
    # alarmed at +0.35 m; the fault falls to 0.08 m: a step back of 0.27 m, beyond a weak step but short
    # of an onset, cancels most of the tracked bias and ends the alarm at once
    detector = EvidenceDetector()
    schedule = lambda k: {"6": 0.35} if 30 <= k < 60 else ({"6": 0.08} if 60 <= k < 80 else {})  # noqa: E731
    alarms = _run(detector, schedule, 90, seed=6)
    assert all("6" in a for a in alarms[32:60])
    assert not any("6" in a for a in alarms[62:])


def test_a_step_back_should_end_a_fault_whose_tracked_bias_grew_past_it():
    # Node 5 steps +1 m. Its placements (a node of weak geometry) put its bias at 2.8 m, where the tracked
    # bias grows, then say nothing (information 0.05). The step back of 1 m cancels the step that started
    # the fault though not half of the tracked bias: it ends the fault.
    detector = EvidenceDetector()
    rng = np.random.default_rng(5)
    alarms = []
    for k in range(100):
        t = k * PERIOD
        evidence = _range_evidence(t, {"5": 1.0} if 30 <= k < 70 else {}, rng)
        if "5" in detector.alarmed:
            weak = AlarmedEvidence(
                2.8, 1.5 if k < 60 else 0.05, np.zeros(2), release_llr=-3.0 if k < 70 else 10.0
            )
            evidence = replace(evidence, alarmed={"5": weak})
        alarms.append(set(detector.update(t, evidence).alarmed))
        if k == 69:
            assert detector.bias("5") > 2.0
    assert all(a == {"5"} for a in alarms[31:70])
    assert not any(alarms[72:])


@pytest.mark.slow
@pytest.mark.parametrize(
    ("cell", "repetition"),
    [
        # an honest node at the edge level-alarmed at -1.7 m: one link read short against the blocked
        # robot, whose own NLOS links had bent its position away
        ("firmware/N8/+0.1m/mid/moving/nlos-blocked/off0", 0),
        # a node of little information whose level estimates wandered around +1 m: the onset of its
        # fault was taken for the end of that bias, and the fault's end for a new fault
        ("firmware/N8/+1m/mid/moving-hull/nlos-gamma/off0", 1),
        # a neighbour's links while a released node stepped back, with NLOS ending on another link
        ("firmware/N8/+2m/mid/moving/nlos-blocked/off0", 1),
        # two NLOS episodes of the NLOS robot ending together carried its trimmed-mean step
        ("firmware/N8/+1m/mid/moving/nlos-exp0.5/off0", 0),
        # the NLOS robot of a swarm of 16, in NLOS on many of its links at once
        ("plain/N16/nominal/nlos-gamma/off0", 1),
        # a fault's onset taken for the end of a bias the levels had shown, and its end for a new fault
        ("plain/N8/+0.6m/mid/moving/nlos-exp+faulty/off0", 1),
        # the NLOS robot 5 from the first frame: its refits ran to -1.4 to -2.4 m, leaving little noise, at a
        # median z of 4.5 (upper quartile 5.3); followed, a median rule alone at 0.6 of the threshold
        # excluded it from 1.6 s to 13.2 s
        ("firmware/N8/-3m/mid/moving/nlos-gamma/off0", 1),
        # an honest node 4 beside the NLOS robot at 0.03 m of noise, its refits at +0.5-1 m with z 7-20 but
        # leaving 1.5 times the pooled noise: followed on those refits, it was excluded 2 s
        ("plain/N8/nominal/nlos-exp/off0/noise0.03", 1),
        # robots at 1 m/s: node 3's +0.3 m fault ended in a step back of z 3.2, short of the threshold, with
        # the frame's placements favouring no bias by an LLR of 6; the release CUSUM, capped per frame, held
        # it 4 frames more
        ("plain/N8/+0.3m/mid/moving/nlos-gamma/off0/speed1", 0),
    ],
)
def test_stress_cells_that_once_excluded_an_honest_node_should_stay_within_the_budget(cell, repetition):
    numbers = run_repetition(cell, repetition)
    assert numbers.nominal_frames > 100
    assert numbers.false_exclusions <= 0.01 * numbers.nominal_frames


@pytest.mark.slow
def test_a_robot_turning_at_the_edge_of_a_swarm_of_16_should_be_released_as_its_step_keeps_growing():
    # robot 5, at the edge with its peers on one side, turns 2 s into the run: its 14 links' line
    # predictions err alike by +0.15-0.19 m, seen twice, and it is alarmed at 2.2 s. While it settles the
    # step grows to +0.44 m (2.4 times) and the frames' placements read +0.03 to +0.2 m: it was excluded
    # until the frames refuted it at 3.2 s (10 frames)
    numbers = run_repetition("plain/N16/nominal/nlos-exp/off0", 1)
    assert numbers.nominal_frames > 300
    assert numbers.false_exclusions <= 6


@pytest.mark.slow
def test_a_fault_recurring_after_an_end_judged_unseen_should_open_a_fault():
    # node 7's -3 m fault from 18.5 s goes unseen (its short ranges read negative and are refused); its
    # end at 25.4 s is judged the end of a fault never alarmed, and its recurrence at 30.2 s, a step
    # cancelling that end, must still open a fault: the node's levels went back to zero in between
    numbers = run_repetition("firmware/N8/-3m/mid/moving/nlos-gamma/off0", 1)
    assert len(numbers.onset_latencies) == 3
    assert numbers.onset_latencies[-1] <= 1.0
    assert numbers.false_exclusions == 0


@pytest.mark.slow
def test_a_step_alarm_should_stay_while_its_fault_lasts_when_the_step_overestimated_it():
    # swarm of 6, node 3 +1 m from 20.7 s to 25.9 s: its step read 1.21 m, and judged against that bias
    # the fault's frames (free-bias placements at about 0.7 m, little information) favoured none, which
    # released it after 1.2 s; the tracked bias now comes back down to what the placements show
    numbers = run_repetition("plain/N6/+1m/mid/moving/nlos-gamma/off0", 0)
    assert numbers.observable_frames > 150
    assert numbers.right_observable >= 0.98 * numbers.observable_frames
    assert numbers.false_exclusions == 0


@pytest.mark.slow
def test_a_step_alarm_that_the_frames_refute_should_be_released_before_confirm_s():
    # node 4 ramps to +0.53 m unseen (its position takes up the bias) and its end at 17.1 s steps back
    # by 0.49 m: geometry takes the step for an onset. The frames after it favour no bias clearly (LLR 2-7
    # with little information, 0.16-0.35), and three of them net now release it, at 18.3 s, where
    # confirm_s held it until 20.2 s (31 frames)
    numbers = run_repetition("plain/N8/+1m@0.05m/s/mid/moving/nlos-gamma/off0/fault10-20s", 1)
    assert numbers.nominal_frames > 100
    assert numbers.false_exclusions <= 14


@pytest.mark.slow
def test_a_fault_of_the_opposite_sign_to_an_honest_nodes_faint_step_should_alarm():
    # at 0.03 m of noise, node 7 turns at 4.7 s: a shared step of -0.17 m, short of the threshold, is
    # remembered as a fault's possible start. Its +0.3 m fault from 7.1 s (z 10) cancelled it to within
    # half of itself and was taken for its end; that fault's end at 13 s was then judged the end of another
    # never alarmed, and the recurrence at 17.1 s the step back of that one: neither fault was alarmed. Its
    # levels after the turn read no bias, to within 0.04 m: both are now alarmed in their first frame
    numbers = run_repetition("plain/N8/+0.3m/mid/moving/nlos-gamma/off0/noise0.03", 0)
    assert numbers.onset_latencies == (1.0, 1.0, 1.0)
    assert numbers.right_observable == numbers.observable_frames > 150
    assert numbers.false_exclusions == 0


@pytest.mark.slow
def test_an_honest_node_should_not_be_alarmed_on_a_refit_that_takes_up_another_links_nlos():
    # node 4 at fault (excluded) and the NLOS robot 5's link to 8 reading about 1.5 m long: the frame's
    # least-squares fit spreads it over every link (robust noise 0.25 m against 0.07 m pooled). Node 3,
    # honest and placed to within 0.03 m, refits with a bias of -2.4 to -3.0 m and moves 3 m: that takes
    # up some of the spread, z 8-9 in units of the pooled noise, and it was level-alarmed on -1.7 m for
    # 2 s. The refit leaves 0.35 m of noise: its z is now in that unit
    numbers = run_repetition("plain/N8/+0.6m/mid/moving/nlos-exp/off0", 1)
    assert numbers.fault_frames > 150
    assert numbers.wrong == 0
    assert numbers.right_observable == numbers.observable_frames > 80


@pytest.mark.slow
def test_a_small_onset_seen_in_two_frames_should_alarm_at_once():
    # node 8 +0.3 m from 4.61 s: its step reads z 5.74 and 5.60 in its two frames, short of the onset
    # threshold in each; jointly beyond it, the node is excluded from the second frame on (a level alarm
    # took 3.5 s before)
    numbers = run_repetition("plain/N8/+0.3m/mid/moving/nlos-gamma/off0", 0)
    assert numbers.onset_latencies == (1.0,)
    assert numbers.right_observable == numbers.observable_frames > 40
    assert numbers.false_exclusions == 0


@pytest.mark.slow
def test_a_fault_from_the_first_frame_should_be_alarmed_on_its_exact_refits():
    # node 7 +1 m from the first frame, no step ever: its exact refits read z 5-10 at about +1 m frame by
    # frame (beyond the threshold of 7 in half of them), none within noise since its first frame; their
    # median alarms it 0.6 s in (it went unexcluded for all 40 s before)
    numbers = run_repetition("plain/N8/+1m/start/moving/nlos-gamma/off0", 0)
    assert numbers.onset_latencies[0] <= 8.0
    assert numbers.right_observable > 0.4 * numbers.observable_frames > 100


@pytest.mark.slow
@pytest.mark.parametrize(
    ("cell", "repetition", "latency"),
    [
        # node 3 +3 m from the first frame, at the edge: the fault-free fit spreads its bias, its frames read
        # a noise of 0.15-0.26 m (0.19 pooled) where its refit leaves 0.06-0.14 m, and they look clean. Probed
        # in turn with the others, it had a refit in about a third of the frames, too few to persist, and
        # was excluded after 100 frames
        ("plain/N8/+3m/start/moving/nlos-gamma/off0", 1, 8.0),
        # the same for a node reading 2 m short (84 frames before)
        ("firmware/N8/-2m/start/moving/nlos-gamma/off0", 1, 0.0),
    ],
)
def test_a_fault_from_the_first_frame_whose_refits_explain_its_frames_should_be_followed_to_an_alarm(
    cell, repetition, latency
):
    numbers = run_repetition(cell, repetition)
    assert numbers.onset_latencies[0] <= latency
    assert numbers.right_observable >= 0.95 * numbers.observable_frames > 300
    assert numbers.false_exclusions == 0


@pytest.mark.slow
def test_a_fault_that_ramps_in_should_be_alarmed_on_its_exact_refits():
    # node 4's bias grows at 0.1 m/s to +1 m from 7.9 s to 23.1 s: no step, and its exact refits had been
    # within noise before the ramp, which kept it out of the exact-median rule for good (0 of 144 frames)
    numbers = run_repetition("firmware/N8/+1m@0.1m/s/mid/moving/nlos-gamma/off0/fault10-20s", 1)
    assert numbers.onset_latencies[0] <= 10.0
    assert numbers.observable_frames > 100
    assert numbers.right_observable > 0.25 * numbers.observable_frames
    assert numbers.false_exclusions == 0


@pytest.mark.slow
def test_a_fault_from_the_first_frame_should_gather_its_window_from_the_exact_median_bar():
    # node 4 +0.6 m from the first frame: its exact refits straddle the threshold of 7, and only the frames
    # beyond it entered its window for a common bias: 87 frames to the alarm. Followed (refitted every
    # frame), its refits read a median z of about 5, short of the median rule's 5.25 that the refits of the
    # frames that looked anomalous had passed, and it took 59 frames; a followed node's median is held to
    # 0.6 of the threshold, with its upper quartile beyond it
    numbers = run_repetition("firmware/N8/+0.6m/start/moving/nlos-gamma/off0", 1)
    assert numbers.onset_latencies[0] <= 10.0
    assert numbers.right_observable >= 0.95 * numbers.observable_frames > 300


@pytest.mark.slow
def test_a_real_node_reading_long_from_the_first_frame_should_be_excluded_past_a_blocked_period():
    # The bundled real log with node 4 (inside the swarm, its bias observable at about 7 sigma) reading
    # +0.4 m on every link from the first frame: its exact refits read +0.3-0.4 m at z 7-9, never within
    # noise, a bias a robot blocked on all its links could read, and it was excluded in 32 % of frames.
    # Past the longest blocked period (BLOCKED_MEMORY_S) it is a node fault.
    log = read_range_log(bundled_path("tiers-uwb-relloc-case4", "ranges.csv"))
    biased = tuple(
        replace(m, range_m=m.range_m + 0.4) if "4" in (m.src, m.dst) else m for m in log.measurements
    )
    frames = list(replay(RangeLog(biased, source="test"), default_frame_config()))
    start = frames[0].t
    late = [f for f in frames if f.t - start > 8.0]
    assert len(late) > 250
    assert all("4" in f.excluded for f in late)
    assert not any(set(f.excluded) - {"4"} for f in frames)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("cell", "repetition"),
    [
        # node 7 +0.3 m from 6.4 s to 14.4 s with exponential NLOS: its tracked bias grew to 1.04 m and the
        # CUSUM released it at 7.9 s; the fault's end (-0.27 m) takes back its onset step (+0.35 m), not
        # that bias, and must end the fault instead of opening a new one (held 3 s)
        pytest.param("plain/N8/+0.3m/mid/moving/nlos-exp/off0", 0, id="end-of-a-fault-released-on-its-cusum"),
        # NLOS robot 5: link 1-5 marked in NLOS by its own step (+0.49 m) steps back at 27.4 s; the frames
        # before still hold its NLOS reading, and with it in, one common bias (+0.22 m) explained node 5's
        # links in 0.94 of them: it was excluded 0.6 s
        pytest.param("plain/N8/-0.1m/mid/moving/nlos-gamma/off0", 0, id="link-whose-nlos-just-ended"),
        # node 5's links are in NLOS together from the first frame at about +0.3 m each: its exact refits
        # stand at +0.3 m (z 5-10) as a fault's would, a bias NLOS alone gives a blocked robot; it was
        # excluded 2.7 s
        pytest.param(
            "firmware/N8/+3m/mid/moving/nlos-blocked/off0", 0, id="robot-blocked-from-the-first-frame"
        ),
        # nodes 8 and 9 +0.3 m together from 15.7 s to 22.6 s: link 8-9 steps by both faults, so neither
        # node's links step evenly; node 9 was alarmed, node 8 never, and its end (-0.27 m) opened a fault
        # of its own (held 1.5 s)
        pytest.param("firmware/N10/2x+0.3m/mid/moving/nlos-gamma/off0", 0, id="two-nodes-that-step-together"),
        # nodes 7 and 9 +0.3 m together from 6.7 s to 13.0 s; node 9 alarmed, node 7's level tests saw it
        # at +0.3 m (z 6.5-8.8), but node 9's release at 13.0 s restarted every node's levels, and node 7's
        # end a frame later had nothing to be judged an end by: it was excluded 1.1 s
        pytest.param(
            "plain/N10/2x+0.3m/mid/moving/nlos-gamma/off0", 0, id="end-just-after-another-nodes-release"
        ),
        # the blocked robot 5 goes into NLOS on most of its links at 2.9 s, unevenly (+0.1 to +0.5 m), read
        # as one shared step of +0.30 m whose direction geometry cannot tell; a change of the robot's own
        # motion explains its links' innovations better: it was excluded 2.2 s
        pytest.param("firmware/N8/+0.1m/mid/moving/nlos-blocked/off0", 1, id="blocked-robot-read-as-a-step"),
        # the blocked robot 5 of a swarm with two faulty nodes: at 16.2 s seven of its links read a little
        # long and two by about a metre; a fifth trimmed off each end of its nine links left one of the two
        # in its step, +0.23 m (z 6.1, against +0.13 m without it): it was excluded 1.2 s
        pytest.param("firmware/N10/2x+1m/mid/moving/nlos-blocked/off0", 1, id="blocked-robot-one-link-far"),
        # node 5 in NLOS on five of its seven links (+0.13 to +0.83 m) at 0.03 m of noise: its honest
        # neighbour 4 at the edge, its own links clean, reads +0.5 to +0.8 m in its exact refits against the
        # positions node 5 bent, and one common bias explained its window: excluded 13 s. Placed against the
        # others fitted without node 5 as well (the other strongest candidate, whose links are no one bias),
        # it shows none
        pytest.param(
            "plain/N8/nominal/nlos-exp/off0/noise0.03", 1, id="beside-a-robot-in-nlos-on-most-links"
        ),
        # robot 13 of a swarm of 16, blocked from the first frame: 5-7 of its 13 unmarked links read
        # +0.3 to +0.55 m; with NLOS allowed on 4 of them, one common bias of +0.23 m explained its window
        # better in 0.9 of the frames: it was excluded 3.1 s
        pytest.param(
            "firmware/N16/+1m/mid/moving/nlos-blocked/off0", 1, id="big-swarm-robot-blocked-on-half-its-links"
        ),
        # at 0.03 m of noise, robot 8 at the swarm's edge bounces off the wall at 20.45 s: the lines fitted
        # across the bounce predict all its ranges too long, a shared step of -0.14 m at 21.0 s that
        # geometry cannot tell from a bias; its link histories changed slope at the bounce, and did not
        # jump: it was excluded 3.1 s
        pytest.param(
            "plain/N8/nominal/nlos-none/off0/noise0.03/link0.1",
            0,
            id="robot-bouncing-off-a-wall-in-low-noise",
        ),
        # at 1 m/s robot 3 bounces off a wall: its ranges' rates change by up to 2 m/s, a shared step of
        # -0.52 m two frames later, and placed near where it was a frame before (0.15 m) it reads as a
        # bias; its link histories changed slope and did not jump: it was excluded 1.0 s
        pytest.param("plain/N8/nominal/nlos-none/off0/speed1", 0, id="fast-robot-bouncing-off-a-wall"),
        # the same robot turning beside the NLOS robot, whose link to it had restarted its history (4
        # measurements): the others' histories bent, and it was excluded 1.7 s
        pytest.param("plain/N8/nominal/nlos-gamma/off0/speed1", 1, id="fast-robot-turning-beside-nlos"),
        # the same with a fault elsewhere: robot 6, turning at the edge, was excluded 2.1 s
        pytest.param("plain/N8/+1m/mid/moving/nlos-gamma/off0/noise0.03", 0, id="robot-turning-in-low-noise"),
        # pairs ranged at 2-5 Hz: the blocked robot 5, 0.7 s into a blocked period, four of its seven links
        # +0.32 to +0.35 m alike, was alarmed on a common bias of +0.30 m over its first five frames as a
        # level candidate, and excluded 1.5 s
        pytest.param(
            "plain/N8/nominal/nlos-blocked/off0/rate2-5Hz", 1, id="blocked-robot-over-a-short-window"
        ),
        # 16 modules used with the nominal antenna delay: node 6's links read 0.14 m shorter than the swarm's
        # common offset from the first frame (its unit's own delay, no fault); its 15 links showed it at
        # z 6-7, and it was level-alarmed on -0.13 m 0.7 s in and excluded 28 s
        pytest.param(
            "firmware/N16/nominal/nlos-gamma/off0/uncal", 3, id="uncalibrated-antenna-delay-of-a-big-swarm"
        ),
    ],
)
def test_no_honest_robot_should_be_excluded_where_an_end_or_nlos_reads_like_an_onset(cell, repetition):
    numbers = run_repetition(cell, repetition)
    assert numbers.nominal_frames > 150
    assert numbers.false_exclusions == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_the_pooled_offset_should_not_take_up_a_bias_present_from_the_first_frame(seed):
    # 8 nodes, no common offset, node 1 reading 1 m long from the first frame: the frames that estimate
    # the offset (before the pool fixes it) fit it with that node's bias, not through the fault-free fit
    # (which lends it about a quarter of the bias: +0.25 m)
    from protocol.types import RangeMeasurement

    rng = np.random.default_rng(seed)
    ids = tuple(str(k) for k in range(1, 9))
    pos = rng.uniform(0.0, 8.0, size=(len(ids), 2))
    tracker = FrameEstimator(default_frame_config())
    for k in range(30):
        t = PERIOD * (k + 1)
        batch = []
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                d = float(np.linalg.norm(pos[a] - pos[b])) + rng.normal(0.0, SIGMA) + (1.0 if a == 0 else 0.0)
                batch.append(RangeMeasurement(t - 0.05, ids[a], ids[b], d))
        tracker.add(batch)
        tracker.frame(t, ids)
    assert tracker.offsets.value is not None and abs(tracker.offsets.value) < 0.03, tracker.offsets.value


@pytest.mark.parametrize("seed", [1, 4])
def test_a_fault_should_be_level_alarmed_while_honest_nodes_keep_stepping_by_less(seed):
    # 12 static nodes; node 1's ranges ramp up to 1 m long over 2 s from frame 30 (no step to alarm it),
    # while the other nodes read 0.12 m long in turn, 0.5 s each: in most frames some node steps or settles,
    # as in a big swarm, where the bias not yet alarmed bends the others' steps too. Those steps are too
    # small to have made node 1's common bias, and must not keep its level alarm off.
    from protocol.types import RangeMeasurement

    rng = np.random.default_rng(seed)
    n = 12
    ids = tuple(str(k) for k in range(1, n + 1))
    pos = rng.uniform(0.0, 10.0, size=(n, 2))
    tracker = FrameEstimator(default_frame_config())
    excluded = []
    for k in range(100):
        t = PERIOD * (k + 1)
        ramp = min(1.0, max(0.0, (k - 30) * 0.05))
        stepping = 1 + ((k + 3) // 5) % (n - 1)
        batch = []
        for a in range(n):
            for b in range(a + 1, n):
                d = float(np.linalg.norm(pos[a] - pos[b])) + rng.normal(0.0, SIGMA)
                d += ramp if 0 in (a, b) else 0.0
                d += 0.12 if stepping in (a, b) else 0.0
                batch.append(RangeMeasurement(t - 0.05, ids[a], ids[b], d))
        tracker.add(batch)
        excluded.append(set(tracker.frame(t, ids).excluded))
    assert sum("1" in e for e in excluded[30:]) > 35  # of 70 (the version before: 0 and 29)
    assert not any(e - {"1"} for e in excluded)


def _frame_with_information(node: str, information: float, links: int = 7) -> FrameEvidence:
    """A frame whose fit gives ``node``'s links a residual projection with ``1^T P 1 = information``."""
    peers = tuple(str(k) for k in range(10, 10 + links))
    projection = np.full((links, links), information / links**2)
    return FrameEvidence({node: NodeEvidence(peers, np.zeros(links), projection)}, {}, {}, 0.05)


@pytest.mark.parametrize(
    ("informations", "hidden"),
    [
        # a node at the edge, its peers in a narrow cone: a 0.42 m bias leaves 0.6 noise units (in the
        # frame before its step and in the step's own)
        ((0.005, 0.004), True),
        # one of the two frames sees it at 4.6 noise units: not hidden
        ((0.005, 0.3), False),
        ((0.3, None), False),
        # no frame fitted the node: nothing says geometry hides it
        ((None, None), False),
    ],
)
def test_a_steps_bias_should_be_hidden_only_where_no_frame_sees_it(informations, hidden):
    frames = [None if i is None else _frame_with_information("3", i) for i in informations]
    assert _hidden(frames, "3", -0.42, 0.05) is hidden


@pytest.mark.parametrize(
    ("tests", "leaned"),
    [
        # linearised levels at +0.29 m (z 2) before a step of -0.47 m: it takes them back to within half
        (_tests(0, 0.29, 2.0), True),
        # ... or exact refits at +0.41 m
        (_tests(1, 0.41, 1.5), True),
        # levels at +0.2 m take back less than half of the step
        (_tests(0, 0.2, 2.0), False),
        # within noise (median z 0.6)
        (_tests(0, 0.29, 0.6), False),
        # on the step's own side
        (_tests(0, -0.29, 2.0), False),
        # one of them on the step's side
        ((*_tests(0, 0.29, 2.0), (11.2, 0, 0, -0.1, 1.0)), False),
        # fewer than the persistence asks for
        (_tests(0, 0.29, 2.0, count=4), False),
    ],
)
def test_a_step_should_have_leaned_back_only_after_levels_it_takes_back(tests, leaned):
    assert _leaned_back(tests, -0.47, EvidenceConfig()) is leaned


def test_a_held_alarm_should_be_alarmed_but_not_shown_until_confirmed():
    detector = EvidenceDetector()
    held = _Alarm(-0.47, 22.5, -0.47, onset=-0.47, hidden=True)
    shown = _Alarm(0.8, 20.0, 0.8, onset=0.8)
    detector._state = replace(_State(), alarms={"2": held, "5": shown})
    assert detector.alarmed == ("2", "5")
    assert detector.held == ("2",)
    assert detector.shown == ("5",)
    confirmed = replace(held, support=EvidenceConfig().confirm)
    detector._state = replace(detector._state, alarms={"2": confirmed, "5": shown})
    assert detector.held == ()
    assert detector.shown == ("2", "5")


def test_the_end_of_an_unseen_fault_at_the_edge_should_exclude_no_one():
    # 8 nodes, node 1 at the edge with the others in a cone of +-0.6 rad, 4-9 m away and wandering 0.3 m;
    # node 1 reads 0.45 m long from the first frame for 10 s, a bias its position takes up (never found).
    # Its end steps all its links by -0.45 m, its linearised levels having leaned +0.25 m (z 1.7-1.9):
    # geometry cannot tell an end from an onset, and the version before excluded it 3.1 s (until confirm_s).
    from protocol.types import RangeMeasurement

    rng = np.random.default_rng(1)
    n = 8
    ids = tuple(str(k) for k in range(1, n + 1))
    angles, distances = rng.uniform(-0.6, 0.6, n - 1), rng.uniform(4.0, 9.0, n - 1)
    pos = np.vstack([[0.0, 0.0], np.c_[distances * np.cos(angles), distances * np.sin(angles)]])
    tracker = FrameEstimator(default_frame_config())
    excluded, held = [], []
    for k in range(200):
        t = PERIOD * (k + 1)
        wander = 0.3 * np.c_[np.sin(0.2 * t + np.arange(n - 1)), np.cos(0.15 * t + 2 * np.arange(n - 1))]
        now = pos + np.vstack([[0.0, 0.0], wander])
        batch = []
        for a in range(n):
            for b in range(a + 1, n):
                d = float(np.linalg.norm(now[a] - now[b])) + rng.normal(0.0, SIGMA)
                d += 0.45 if a == 0 and k < 100 else 0.0
                batch.append(RangeMeasurement(t - 0.05, ids[a], ids[b], d))
        tracker.add(batch)
        excluded.append(set(tracker.frame(t, ids).excluded))
        held.append(set(tracker.detector.held))
    assert any("1" in h for h in held[100:])  # alarmed on the step, and held
    assert not any(excluded[100:])
    assert not any(e - {"1"} for e in excluded)
