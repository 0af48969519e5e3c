"""Tests of the scoring library on hand-made frames, truth and labels."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.estimation import crb_position_rmse
from protocol.logs import FrameRecord, Labels, Truth, write_frames, write_labels, write_truth
from sim_harness.score import (
    DEFAULT_SIGMA_M,
    FaultOutcome,
    Score,
    ScoreInputError,
    classify_fault_frame,
    format_table,
    read_observability,
    roc_auc,
    score_frames,
    score_run,
)

SIGMA = 0.07
PERIOD = 0.1
LAYOUT = {
    "1": (0.0, 0.0),
    "2": (4.0, 0.0),
    "3": (4.0, 3.0),
    "4": (0.0, 3.5),
    "5": (2.0, 6.0),
    "6": (6.0, 5.0),
}


def _truth(layout: Mapping[str, tuple[float, float]] = LAYOUT) -> Truth:
    """Static truth: every node at its layout position, always."""
    return Truth.from_rows([(0.0, node, x, y) for node, (x, y) in layout.items()])


def _labels(rows: Sequence[tuple[float, Sequence[str]]] = ()) -> Labels:
    return Labels.from_rows([(t, tuple(ids)) for t, ids in rows])


def _frame(
    t: float,
    excluded: Sequence[str] = (),
    positions: Mapping[str, Sequence[float]] | None = None,
    scores: Mapping[str, float] | None = None,
    links: Sequence[tuple[str, str]] = (),
) -> FrameRecord:
    return FrameRecord(
        t=t,
        positions=dict(LAYOUT) if positions is None else positions,
        excluded=tuple(excluded),
        scores=scores or {},
        links=tuple(links),
    )


def _transformed(layout: Mapping[str, tuple[float, float]], angle: float, shift, mirror: bool) -> dict:
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]]) @ (np.diag([1.0, -1.0]) if mirror else np.eye(2))
    return {n: tuple(rot @ np.array(p) + np.asarray(shift)) for n, p in layout.items()}


def test_classify_should_follow_the_papers_classes() -> None:
    assert classify_fault_frame({"3"}, {"3"}) is FaultOutcome.RIGHT
    assert classify_fault_frame({"3"}, {"3", "5"}) is FaultOutcome.RIGHT
    assert classify_fault_frame({"3", "4"}, {"3"}) is FaultOutcome.OTHER
    assert classify_fault_frame({"4"}, {"3"}) is FaultOutcome.OTHER
    assert classify_fault_frame(set(), {"3"}) is FaultOutcome.NONE


def test_perfect_estimates_should_score_zero_error_and_all_right() -> None:
    labels = _labels([(0.0, []), (1.0, ["3"]), (2.0, [])])
    # a frame holds the ranges of the period before it: frames 11..20 hold the fault
    frames = [_frame(k * PERIOD, excluded=["3"] if 10 < k <= 20 else []) for k in range(30)]
    score = score_frames(frames, _truth(), labels, SIGMA)
    assert score.frames == 30 and score.fault_frames == 10 and score.nominal_frames == 20
    assert score.fault.right_pct == 100.0 and score.fault.exact_pct == 100.0
    assert score.fault.other == 0 and score.fault.none == 0
    assert score.nominal.false_alarms == 0 and score.nominal.false_alarm_pct == 0.0
    for stats in (score.position.nominal, score.position.fault, score.position.overall):
        assert stats.rmse_m == pytest.approx(0.0, abs=1e-9)
        assert stats.p95_m == pytest.approx(0.0, abs=1e-9)
        assert stats.rmse_over_crb == pytest.approx(0.0, abs=1e-6)
    assert score.position.honest_placed_pct == 100.0
    assert score.position.overall.samples == 20 * 6 + 10 * 5  # faulty node left out on fault frames
    assert set(score.position.per_node) == set(LAYOUT)
    assert score.of_all_frames.right_pct == pytest.approx(100 / 3)
    assert score.of_all_frames.nominal_clean_pct == pytest.approx(200 / 3)


@pytest.mark.parametrize("mirror", [False, True])
def test_rotated_reflected_translated_frame_should_score_zero_error(mirror: bool) -> None:
    moved = _transformed(LAYOUT, angle=2.1, shift=(-13.0, 7.5), mirror=mirror)
    score = score_frames([_frame(0.0, positions=moved)], _truth(), _labels(), SIGMA)
    assert score.position.overall.samples == 6
    assert score.position.overall.rmse_m == pytest.approx(0.0, abs=1e-9)


def test_three_dimensional_positions_should_be_scored_in_x_and_y() -> None:
    truth = Truth.from_rows([(0.0, n, x, y, 0.3) for n, (x, y) in LAYOUT.items()])
    lifted = {n: (x + 1.0, y, 5.0) for n, (x, y) in LAYOUT.items()}
    score = score_frames([_frame(0.0, positions=lifted)], truth, _labels(), SIGMA)
    assert score.position.overall.samples == 6
    assert score.position.overall.rmse_m == pytest.approx(0.0, abs=1e-9)


def test_no_frames_should_give_an_empty_score() -> None:
    score = score_frames([], _truth(), _labels(), SIGMA)
    assert score.frames == 0 and score.duration_s is None
    assert score.fault.right_pct is None and score.position.overall.rmse_m is None
    assert "frames 0" in format_table(score)


def test_faulty_node_position_should_not_affect_honest_error() -> None:
    wrong = dict(LAYOUT)
    wrong["5"] = (40.0, -30.0)
    score = score_frames([_frame(1.0, positions=wrong)], _truth(), _labels([(0.0, ["5"])]), SIGMA)
    assert score.position.fault.samples == 5
    assert score.position.fault.rmse_m == pytest.approx(0.0, abs=1e-9)
    assert "5" not in score.position.per_node


def test_position_error_should_match_a_known_perturbation_and_the_crb() -> None:
    rng = np.random.default_rng(3)
    noisy = {n: tuple(np.array(p) + rng.normal(0.0, 0.05, 2)) for n, p in LAYOUT.items()}
    score = score_frames([_frame(0.0, positions=noisy)], _truth(), _labels(), SIGMA)
    est = np.array([noisy[n] for n in LAYOUT])
    tru = np.array([LAYOUT[n] for n in LAYOUT])
    # independent alignment: orthogonal Procrustes by SVD, with reflection allowed
    u, _, vt = np.linalg.svd((tru - tru.mean(0)).T @ (est - est.mean(0)))
    aligned = (est - est.mean(0)) @ (u @ vt).T + tru.mean(0)
    errors = np.linalg.norm(aligned - tru, axis=1)
    stats = score.position.nominal
    assert stats.rmse_m == pytest.approx(float(np.sqrt(np.mean(errors**2))), rel=1e-9)
    assert stats.median_m == pytest.approx(float(np.median(errors)), rel=1e-9)
    crb = crb_position_rmse(tru, SIGMA)
    assert stats.crb_rms_m == pytest.approx(crb, rel=1e-12)
    assert stats.rmse_over_crb == pytest.approx(stats.rmse_m / crb, rel=1e-12)
    assert score.position.per_node["3"].rmse_m == pytest.approx(errors[2], rel=1e-9)


def test_frames_with_too_few_honest_placed_nodes_should_be_skipped() -> None:
    sparse = {n: LAYOUT[n] for n in ("1", "2")}
    score = score_frames([_frame(0.0, positions=sparse), _frame(0.1)], _truth(), _labels(), SIGMA)
    assert score.position.frames_skipped == 1
    assert score.position.overall.frames == 1
    assert score.position.honest_placed_pct == pytest.approx(100 * 8 / 12)
    assert any("fewer than 3" in note for note in score.notes)


def test_wrong_and_missing_exclusions_should_count_as_other_and_none() -> None:
    labels = _labels([(0.0, ["3"])])
    frames = [
        _frame(0.1, excluded=["3"]),
        _frame(0.2, excluded=["4"]),
        _frame(0.3, excluded=["3", "4"]),
        _frame(0.4, excluded=[]),
    ]
    score = score_frames(frames, _truth(), labels, SIGMA)
    assert (score.fault.right, score.fault.other, score.fault.none) == (1, 2, 1)
    assert score.fault.right_pct == 25.0 and score.fault.other_pct == 50.0 and score.fault.none_pct == 25.0


def test_false_alarms_should_be_counted_per_node_on_nominal_frames() -> None:
    frames = [_frame(0.0, ["4"]), _frame(0.1, ["4", "6"]), _frame(0.2), _frame(0.3), _frame(0.4, ["5"])]
    labels = _labels([(0.0, []), (0.3, ["5"])])
    score = score_frames(frames, _truth(), labels, SIGMA)
    assert score.nominal.frames == 4
    assert score.nominal.false_alarms == 2
    assert score.nominal.false_alarm_pct == 50.0
    assert score.nominal.exclusions_per_node == {"4": 2, "6": 1}
    assert score.of_all_frames.nominal_alarm_pct == 40.0
    assert score.of_all_frames.right_pct == 20.0


def test_latency_should_be_measured_per_fault_interval() -> None:
    # frames every 0.1 s from 0 to 4.7 s; frame k holds the ranges of (k-1, k] periods
    # interval A: node 3 faulty over frames 6..15 (0.5-1.5 s), first excluded at frame 9 -> 0.3 s, 3 frames
    # interval B: node 4 faulty over frames 16..20, directly after A: a separate interval, caught at once
    # interval C: node 6 faulty over frames 31..40, never excluded
    # interval D: nodes 3 and 5 over frames 43..47, only both excluded from frame 47 -> 0.4 s
    labels = _labels(
        [(0.0, []), (0.5, ["3"]), (1.5, ["4"]), (2.0, []), (3.0, ["6"]), (4.0, []), (4.2, ["3", "5"])]
    )
    excluded: dict[int, list[str]] = {9: ["3"], 10: ["3"], 13: ["3"], 16: ["4"], 45: ["3"], 47: ["3", "5"]}
    frames = [_frame(round(k * PERIOD, 6), excluded.get(k, [])) for k in range(48)]
    score = score_frames(frames, _truth(), labels, SIGMA)
    lat = score.latency
    assert lat.intervals == 4
    assert lat.detected == 3
    assert lat.latencies_s == pytest.approx((0.3, 0.0, 0.4))
    assert lat.frame_period_s == pytest.approx(PERIOD)
    assert lat.median_s == pytest.approx(0.3)
    assert lat.median_frames == pytest.approx(3.0)
    assert lat.p90_s == pytest.approx(float(np.percentile([0.3, 0.0, 0.4], 90)))


def test_frames_should_be_scored_in_time_order() -> None:
    labels = _labels([(0.0, []), (0.2, ["3"])])
    frames = [_frame(0.5, ["3"]), _frame(0.3), _frame(0.0), _frame(0.4), _frame(0.2)]
    score = score_frames(frames, _truth(), labels, SIGMA)
    assert score.latency.latencies_s == pytest.approx((0.2,))


def _grid(n: int, excluded: Mapping[int, Sequence[str]]) -> list[FrameRecord]:
    """Frames ``k = 0..n-1`` at ``k * PERIOD``, frame ``k`` excluding ``excluded.get(k, ())``."""
    return [_frame(round(k * PERIOD, 6), excluded.get(k, ())) for k in range(n)]


class _SampledLabels:
    """Labels that only answer ``faulty_at`` (no rows): changes are found by sampling."""

    def __init__(self, labels: Labels) -> None:
        self._labels = labels

    def faulty_at(self, t: float) -> frozenset[str]:
        return self._labels.faulty_at(t)


@pytest.mark.parametrize("wrap", [lambda labels: labels, _SampledLabels], ids=["rows", "faulty_at only"])
def test_a_frame_whose_window_straddles_a_label_change_should_be_left_out(wrap) -> None:
    # node 3 faulty over [0.55, 1.05): frame 6 (window 0.5-0.6) and frame 11 (1.0-1.1) hold ranges of both
    labels = wrap(_labels([(0.0, []), (0.55, ["3"]), (1.05, [])]))
    frames = _grid(15, {6: ["4"], 7: ["3"], 10: ["3"], 11: ["3"]})
    score = score_frames(frames, _truth(), labels, SIGMA)
    assert score.left_out_frames == 2
    assert score.frames == 13 and score.fault_frames == 4 and score.nominal_frames == 9  # frames 7..10
    assert (score.fault.right, score.fault.other, score.fault.none) == (2, 0, 2)  # frame 6 is no "other"
    assert score.nominal.false_alarms == 0  # frame 11's exclusion is not counted
    assert score.position.overall.frames == 13 and score.roc.positives == 0
    assert score.of_all_frames.right_pct == pytest.approx(100 * 2 / 13)


def test_a_frame_should_take_its_label_at_the_centre_of_its_window() -> None:
    # node 3 faulty over [0.5, 1.0), changes at frame times: frame 5 holds 0.4-0.5 (nominal), frame 10 holds
    # 0.9-1.0 (fault); no window straddles a change
    labels = _labels([(0.0, []), (0.5, ["3"]), (1.0, [])])
    score = score_frames(_grid(15, {k: ["3"] for k in range(6, 11)}), _truth(), labels, SIGMA)
    assert score.left_out_frames == 0 and score.label_window_s == pytest.approx(PERIOD)
    assert score.fault_frames == 5 and score.fault.right == 5
    assert score.nominal.false_alarms == 0
    assert score.latency.latencies_s == (0.0,)
    # a window of three periods: frame k is labelled at k - 1.5 periods, frames 6 and 7 straddle 0.5
    # and frames 11 and 12 straddle 1.0
    wide = score_frames(
        _grid(15, {k: ["3"] for k in range(8, 11)}), _truth(), labels, SIGMA, label_window_s=0.3
    )
    assert wide.left_out_frames == 4 and wide.label_window_s == 0.3
    assert wide.fault_frames == 3 and wide.fault.right == 3  # frames 8..10
    assert wide.nominal_frames == 8 and wide.nominal.false_alarms == 0


def test_label_window_zero_should_restore_the_label_at_the_frame_time() -> None:
    labels = _labels([(0.0, []), (0.55, ["3"]), (1.0, [])])
    frames = _grid(15, {k: ["3"] for k in range(6, 11)})
    score = score_frames(frames, _truth(), labels, SIGMA, label_window_s=0)
    assert score.left_out_frames == 0 and score.label_window_s == 0.0
    assert score.frames == 15 and score.fault_frames == 4  # frames 6..9: labelled at their own time
    assert score.fault.right == 4
    assert score.nominal.false_alarms == 1 and score.nominal.exclusions_per_node == {"3": 1}  # frame 10
    assert score.release is not None and score.release.latencies_s == pytest.approx((0.1,))
    default = score_frames(frames, _truth(), labels, SIGMA)
    assert default.left_out_frames == 1 and default.fault_frames == 4  # frame 6 left out, frames 7..10
    assert default.nominal.false_alarms == 0 and default.release.latencies_s == (0.0,)


def test_a_label_lag_should_leave_out_the_frames_that_may_hold_the_change() -> None:
    # rows at round starts, up to one round after the change: the change recorded at 0.5 happened in
    # (0.4, 0.5], inside frame 5's window; the one recorded at 1.0 inside frame 10's
    labels = _labels([(0.0, []), (0.5, ["3"]), (1.0, [])])
    frames = _grid(15, {k: ["3"] for k in range(5, 11)})
    score = score_frames(frames, _truth(), labels, SIGMA, label_lag_s=PERIOD)
    assert score.left_out_frames == 2 and score.label_lag_s == PERIOD
    assert score.fault_frames == 4 and score.fault.right == 4  # frames 6..9
    assert score.nominal_frames == 9 and score.nominal.false_alarms == 0
    assert score_frames(frames, _truth(), labels, SIGMA).nominal.false_alarms == 1  # frame 5, without the lag
    assert (
        score_frames(frames, _truth(), labels, SIGMA, label_lag_s=PERIOD, label_window_s=0).left_out_frames
        == 0
    )


@pytest.mark.parametrize("name", ["label_window_s", "label_lag_s"])
@pytest.mark.parametrize("value", [-0.1, math.nan, math.inf, True, "0.1"])
def test_invalid_label_window_or_lag_should_be_rejected(name: str, value) -> None:
    with pytest.raises(ScoreInputError, match=name):
        score_frames([_frame(0.0)], _truth(), _labels(), SIGMA, **{name: value})


def test_a_node_excluded_two_frames_after_its_fault_should_count_two_false_exclusions() -> None:
    # node 3 faulty over [0.5, 1.0): fault frames 6..10, still excluded on frames 11 and 12, re-admitted at 13
    labels = _labels([(0.0, []), (0.5, ["3"]), (1.0, [])])
    score = score_frames(_grid(20, {k: ["3"] for k in range(7, 13)}), _truth(), labels, SIGMA)
    assert score.left_out_frames == 0
    assert score.nominal.false_alarms == 2 and score.nominal.exclusions_per_node == {"3": 2}
    assert score.latency.latencies_s == pytest.approx((0.1,))
    release = score.release
    assert release is not None
    assert (release.intervals, release.released, release.never_released) == (1, 1, 0)
    assert release.latencies_s == pytest.approx((0.2,))
    assert release.median_frames == pytest.approx(2.0) and release.p90_frames == pytest.approx(2.0)
    assert release.frame_period_s == pytest.approx(PERIOD)


def test_a_fault_never_released_before_the_nodes_next_fault_or_the_end_should_be_counted() -> None:
    # node 3 faulty over [0.5, 1.0) and [2.0, 2.5) and excluded from frame 6 to the end; node 4 faulty over
    # [3.0, 3.3), excluded on frames 32 and 33 and re-admitted at once (node 3's exclusion does not delay it);
    # node 5 joins node 3 over [4.0, 4.2), which ends no fault of node 3, and is faulty until the end
    rows = [(0.0, []), (0.5, ["3"]), (1.0, []), (2.0, ["3"]), (2.5, []), (3.0, ["4"]), (3.3, [])]
    labels = _labels([*rows, (3.8, ["3"]), (4.0, ["3", "5"]), (4.2, ["5"])])
    excluded = {k: ["3"] for k in range(6, 45)} | {32: ["3", "4"], 33: ["3", "4"]}
    score = score_frames(_grid(45, excluded), _truth(), labels, SIGMA)
    assert score.left_out_frames == 0
    assert score.latency.intervals == 6  # {3}, {3}, {4}, {3}, {3, 5}, {5}
    release = score.release
    assert release is not None
    # ended: the two faults of node 3 (never released), node 4 (released at once), node 3's third fault (its
    # interval {3, 5} ends it: never released); {3} -> {3, 5} ends nothing and {5} lasts to the end
    assert (release.intervals, release.released, release.never_released) == (4, 1, 3)
    assert release.latencies_s == (0.0,)


def test_onset_latency_should_use_kept_frames_and_be_reported_for_observable_onsets() -> None:
    # node 3 faulty over [0.55, 1.05) and [2.05, 2.55): frames 6, 11, 21 and 26 straddle a change
    labels = _labels([(0.0, []), (0.55, ["3"]), (1.05, []), (2.05, ["3"]), (2.55, [])])
    frames = _grid(30, {6: ["3"], 8: ["3"], 9: ["3"], 21: ["3"], 22: ["3"]})
    values: list[float | None] = [None] * 30
    values[7], values[22] = 8.0, 2.0  # the first kept frames of the two intervals
    score = score_frames(frames, _truth(), labels, SIGMA, observability=values)
    assert score.left_out_frames == 4
    lat = score.latency
    assert (lat.intervals, lat.detected) == (2, 2)
    assert lat.latencies_s == pytest.approx((0.1, 0.0))  # frame 6's exclusion does not count
    assert lat.observable is not None and lat.observable.observable is None
    assert (lat.observable.intervals, lat.observable.detected) == (1, 1)
    assert lat.observable.latencies_s == pytest.approx((0.1,))
    assert lat.observable.median_frames == pytest.approx(1.0)
    assert score_frames(frames, _truth(), labels, SIGMA).latency.observable is None
    point = score_frames(frames, _truth(), labels, SIGMA, observability=values, label_window_s=0)
    assert point.latency.latencies_s == pytest.approx((0.0, 0.0))  # frames 6 and 21 count as fault frames


def test_roc_auc_should_be_one_for_separating_scores_and_half_for_constant() -> None:
    assert roc_auc([2.0, 3.0], [0.0, 1.0, 1.5]) == 1.0
    assert roc_auc([0.0], [1.0, 2.0]) == 0.0
    assert roc_auc([1.0, 1.0], [1.0, 1.0, 1.0]) == 0.5
    assert roc_auc([1.0, 3.0], [2.0, 0.0]) == 0.75
    assert roc_auc([1.0, 2.0], [2.0]) == 0.25  # tie counts one half
    assert roc_auc([], [1.0]) is None
    assert roc_auc([1.0], [float("nan")]) is None


def test_frame_scores_should_give_auc_with_both_choices_of_negatives() -> None:
    labels = _labels([(0.0, []), (0.1, ["3"])])
    nominal_scores = {n: 0.1 for n in LAYOUT}
    fault_scores = {n: 0.2 for n in LAYOUT} | {"3": 5.0, "4": 9.0}  # an honest node outscores the faulty one
    frames = [_frame(0.0, scores=nominal_scores), _frame(0.1, scores=nominal_scores)]
    frames += [_frame(0.2, scores=fault_scores), _frame(0.3, scores=fault_scores)]
    score = score_frames(frames, _truth(), labels, SIGMA)
    assert score.roc.positives == 2
    assert score.roc.negatives == 12 + 10
    assert score.roc.negatives_nominal == 12
    assert score.roc.auc_nominal == 1.0
    assert score.roc.auc == pytest.approx(1.0 - 2 * 2 / (2 * 22))  # each positive loses to the two "4"s


def test_constant_frame_scores_should_give_auc_one_half() -> None:
    labels = _labels([(0.0, []), (0.2, ["3"])])
    frames = [_frame(k * PERIOD, scores={n: 1.0 for n in LAYOUT}) for k in range(4)]
    assert score_frames(frames, _truth(), labels, SIGMA).roc.auc == 0.5
    no_scores = score_frames([_frame(0.0)], _truth(), labels, SIGMA)
    assert no_scores.roc.auc is None


def _observability_case() -> tuple[list[FrameRecord], Labels, list[float | None]]:
    """Ten fault frames: observability and whether the frame excluded the faulty node."""
    values: list[float | None] = [1.0, 2.0, 3.0, 6.0, 7.0, 8.0, 12.0, 15.0, 20.0, None]
    right = [False, False, True, False, True, True, True, True, False, True]
    frames = [_frame((k + 1) * PERIOD, ["3"] if ok else []) for k, ok in enumerate(right)]
    return frames, _labels([(0.0, ["3"])]), values


def test_observability_split_should_be_correct() -> None:
    frames, labels, values = _observability_case()
    ob = score_frames(frames, _truth(), labels, SIGMA, observability=values).observability
    assert ob is not None
    assert ob.frames == 9 and ob.unknown_frames == 1
    assert ob.right_pct == pytest.approx(100 * 5 / 9)
    assert ob.observable_frames == 6
    assert ob.right_pct_observable == pytest.approx(100 * 4 / 6)
    assert ob.clear_frames == 3
    assert ob.right_pct_clear == pytest.approx(100 * 2 / 3)
    assert ob.misses == 4 and ob.misses_unobservable == 2
    assert ob.misses_explained_pct == 50.0
    assert ob.median_sigma == 7.0


def test_observability_by_time_should_match_nearest_frames() -> None:
    frames, labels, values = _observability_case()
    # sampled near the start of the round each frame holds (matched at the centre of the frame's window,
    # half a period before the frame); the last frame has no sample near it
    by_time = {k * PERIOD + 0.01: v for k, v in enumerate(values) if v is not None}
    by_seq = score_frames(frames, _truth(), labels, SIGMA, observability=values).observability
    by_map = score_frames(frames, _truth(), labels, SIGMA, observability=by_time).observability
    assert by_map == by_seq


def test_observability_sequence_of_wrong_length_should_be_rejected() -> None:
    frames, labels, values = _observability_case()
    with pytest.raises(ScoreInputError, match="observability has 9 values but there are 10 frames"):
        score_frames(frames, _truth(), labels, SIGMA, observability=values[:-1])


def test_no_observability_and_no_bad_links_should_leave_those_sections_empty() -> None:
    score = score_frames([_frame(0.0)], _truth(), _labels(), SIGMA)
    assert score.observability is None and score.links is None
    assert "Observability" not in format_table(score)


def test_link_reports_should_be_scored_against_true_bad_links() -> None:
    frames = [
        _frame(0.0, links=[("5", "3")]),
        _frame(0.1, links=[("3", "5"), ("1", "2")]),
        _frame(0.2),
        _frame(0.3, links=[("4", "6")]),
    ]
    fixed = score_frames(frames, _truth(), _labels(), SIGMA, bad_links=[("3", "5")]).links
    assert fixed is not None
    assert (fixed.bad_link_frames, fixed.detected, fixed.false_reports) == (4, 2, 2)
    assert fixed.detection_pct == 50.0 and fixed.false_reports_per_frame == 0.5
    timed = score_frames(
        frames, _truth(), _labels(), SIGMA, bad_links=lambda t: [("3", "5")] if t < 0.15 else [("4", "6")]
    ).links
    assert timed is not None
    assert (timed.bad_link_frames, timed.detected, timed.false_reports) == (4, 3, 1)


def test_invalid_sigma_should_be_rejected() -> None:
    with pytest.raises(ScoreInputError, match="sigma"):
        score_frames([_frame(0.0)], _truth(), _labels(), 0.0)


def _full_score() -> Score:
    frames, labels, values = _observability_case()
    frames = [replace(f, scores={"3": 2.0 + 0.1 * k, "4": 1.0}) for k, f in enumerate(frames)]
    frames.append(_frame(2.0, ["4"], scores={"4": 3.0, "3": 1.0}, links=[("1", "2")]))
    labels = _labels([(0.0, ["3"]), (1.5, [])])
    return score_frames(
        frames, _truth(), labels, SIGMA, observability=[*values, None], bad_links=[("1", "2")]
    )


def test_score_should_survive_a_json_round_trip() -> None:
    score = _full_score()
    text = json.dumps(score.to_dict(), allow_nan=False)
    back = Score.from_dict(json.loads(text))
    assert back == score
    assert isinstance(back.latency.latencies_s, tuple)
    assert back.release is not None and isinstance(back.release.latencies_s, tuple)
    assert back.latency.observable is not None and back.label_window_s == pytest.approx(PERIOD)


def test_score_json_without_the_newer_fields_should_still_load() -> None:
    score = _full_score()
    assert score.release is not None and score.latency.observable is not None
    data = score.to_dict()
    for key in ("release", "left_out_frames", "label_window_s", "label_lag_s"):
        del data[key]
    del data["latency"]["observable"]
    old = Score.from_dict(json.loads(json.dumps(data)))
    assert old.release is None and old.latency.observable is None
    assert old.left_out_frames == 0 and old.label_window_s is None and old.label_lag_s is None
    assert old == replace(
        score,
        release=None,
        left_out_frames=0,
        label_window_s=None,
        label_lag_s=None,
        latency=replace(score.latency, observable=None),
    )
    assert "Release latency" not in format_table(old) and "Detection latency" in format_table(old)


def test_malformed_score_json_should_raise_a_clear_error() -> None:
    data = _full_score().to_dict()
    data["fault"]["right"] = "many"
    with pytest.raises(ScoreInputError, match=r"Score\.fault\.right"):
        Score.from_dict(data)
    data["fault"]["right"] = 6
    del data["latency"]
    with pytest.raises(ScoreInputError, match="latency"):
        Score.from_dict(data)


def test_table_should_contain_the_key_numbers() -> None:
    score = _full_score()
    table = format_table(score)
    assert f"{score.fault.right_pct:.1f}" in table  # 60.0 % right of the fault frames
    assert "false alarms 1/1" in table
    assert "exclusions per node: 4:1" in table
    assert "paper, multilateration" in table and "46.0" in table
    assert f"{score.roc.auc:.3f}" in table
    assert "misses explained" in table and "2/4" in table
    assert "Links: detected 1/11" in table
    assert "node 3" in table
    assert "left out 0 frame(s)" in table
    assert "observable onsets (>= 5 sigma): 0/0 detected" in table
    assert "Release latency: 1/1 ended fault intervals released, 0 never; median 0.00 s" in table


def _write_run(tmp_path: Path, meta: dict | None) -> tuple[Path, Path]:
    run = tmp_path / "run"
    run.mkdir()
    write_truth(run / "truth.csv", [(0.0, n, x, y) for n, (x, y) in LAYOUT.items()])
    write_labels(run / "labels.csv", [(0.0, []), (0.1, ["3"])])
    (run / "observability.csv").write_text("t,observability_sigma\n0.1,12.5\n0.2,4.0\nbad,row\n0.3,nan\n")
    if meta is not None:
        (run / "meta.json").write_text(json.dumps(meta))
    frames_path = tmp_path / "frames.jsonl"
    moved = _transformed(LAYOUT, angle=0.7, shift=(1.0, 2.0), mirror=True)
    frames = [_frame(k * PERIOD, ["3"] if k >= 2 else [], positions=moved) for k in range(5)]
    write_frames(frames_path, frames)
    with frames_path.open("a") as fh:
        fh.write("{not json}\n")
    return run, frames_path


def test_score_run_should_read_a_run_directory(tmp_path: Path) -> None:
    run, frames_path = _write_run(tmp_path, {"sigma": 0.05, "bad_links": [["1", "2"]]})
    score = score_run(run, frames_path)
    assert score.sigma_m == 0.05
    assert score.frames == 5 and score.fault_frames == 3
    assert score.fault.right_pct == 100.0
    assert score.position.overall.rmse_m == pytest.approx(0.0, abs=1e-3)  # positions written to 1e-4 m
    ob = score.observability
    assert ob is not None and ob.frames == 2 and ob.clear_frames == 1 and ob.observable_frames == 1
    assert score.links is not None and score.links.bad_link_frames == 5
    assert any("observability.csv: 2 bad row(s)" in note for note in score.notes)
    assert any("frames.jsonl: 1 bad row(s)" in note for note in score.notes)


def test_score_run_should_take_the_label_lag_from_the_round_rate(tmp_path: Path) -> None:
    run, frames_path = _write_run(tmp_path, {"sigma": 0.05, "round_rate_hz": 10.0})
    score = score_run(run, frames_path)
    assert score.label_lag_s == pytest.approx(0.1)
    assert score.left_out_frames == 1 and score.fault_frames == 3  # frame 1 may hold the change at 0.1
    assert score_run(run, frames_path, label_lag_s=0.0).left_out_frames == 0
    assert score_run(run, frames_path, label_window_s=0.0).fault_frames == 4  # labelled at their own time
    (run / "meta.json").write_text(json.dumps({"round_rate_hz": 0}))
    with pytest.raises(ScoreInputError, match="round_rate_hz"):
        score_run(run, frames_path)


def test_score_run_should_default_sigma_and_tolerate_missing_labels(tmp_path: Path) -> None:
    run, frames_path = _write_run(tmp_path, None)
    (run / "labels.csv").unlink()
    score = score_run(run, frames_path)
    assert score.sigma_m == DEFAULT_SIGMA_M
    assert score.fault_frames == 0 and score.nominal.false_alarms == 3
    assert any("no labels.csv" in note for note in score.notes)
    assert score_run(run, frames_path, sigma=0.1).sigma_m == 0.1


def test_score_run_should_name_missing_or_malformed_inputs(tmp_path: Path) -> None:
    run, frames_path = _write_run(tmp_path, {"sigma": -1})
    with pytest.raises(ScoreInputError, match="sigma"):
        score_run(run, frames_path)
    (run / "meta.json").write_text("{")
    with pytest.raises(ScoreInputError, match=r"meta\.json"):
        score_run(run, frames_path)
    (run / "meta.json").unlink()
    with pytest.raises(ScoreInputError, match="does not exist"):
        score_run(run, tmp_path / "nope.jsonl")
    (run / "truth.csv").unlink()
    with pytest.raises(ScoreInputError, match=r"truth\.csv"):
        score_run(run, frames_path)


def test_read_observability_should_skip_bad_rows_and_require_columns(tmp_path: Path) -> None:
    path = tmp_path / "observability.csv"
    path.write_text("t,observability_sigma,extra\n1.0,3.5,x\n2.0,,y\ninf,1.0,z\n3.0,7.0,w\n")
    values, skipped = read_observability(path)
    assert values == {1.0: 3.5, 3.0: 7.0}
    assert skipped == 2
    path.write_text("t,sigma\n1.0,2.0\n")
    with pytest.raises(ScoreInputError, match="observability_sigma"):
        read_observability(path)
