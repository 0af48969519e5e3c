"""The sans-IO agent core: cores wired directly with bytes, time passed in, no Zenoh."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from agent.core import (
    AgentConfig,
    AgentConfigError,
    AgentCore,
    FrameDone,
    PublishBallot,
    PublishRanges,
    VerdictReached,
)
from agent.estimation import EstimatorConfig, aligned_errors
from agent.estimation.temporal import EvidenceConfig
from agent.tracker import FrameConfig
from agent.voting import VotingConfig
from protocol.codec import MAX_PAYLOAD_BYTES, decode, encode
from protocol.keys import SwarmKeys
from protocol.messages import AgentState, Ballot, Measurement, RangeReport, Suspect
from protocol.types import RangeMeasurement
from sim_harness.shared_estimates import SharedEstimates

KEYS = SwarmKeys("core", "test/core/uwb")
IDS = tuple(str(i) for i in range(1, 9))
CONFIG = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=0.07)))
POSITIONS = np.array(
    [[0.5, 0.5], [7.5, 0.8], [4.0, 4.5], [1.0, 8.0], [7.0, 8.2], [2.5, 3.0], [5.5, 2.0], [3.8, 7.0]]
)
"""Eight static robots in the paper's 8 m x 9 m arena; node "3" sits in the middle."""


def ballot_bytes(voter: str, epoch: int, *names: str) -> bytes:
    return encode(Ballot(voter, epoch, tuple(Suspect(n, 5.0) for n in names)))


def make_core(node: str = "1", now: float = 0.0, **kwargs) -> AgentCore:
    return AgentCore(node, kwargs.pop("config", CONFIG), now, keys=KEYS, **kwargs)


def join_all(core: AgentCore, ids=IDS, now: float = 0.0) -> None:
    for node in ids:
        core.on_member_joined(node, now)


def run_until(core: AgentCore, t_end: float, on_action=None) -> list:
    """Drive ``core`` through its own deadlines up to ``t_end``; returns every action."""
    actions = []
    while core.next_deadline() <= t_end:
        now = core.next_deadline()
        for action in core.tick(now):
            actions.append(action)
            if on_action is not None:
                on_action(now, action)
    return actions


# --------------------------------------------------------------------------------------- configuration


def test_config_should_reject_a_ballot_wait_beyond_the_epoch():
    with pytest.raises(AgentConfigError, match="ballot_wait_s"):
        AgentConfig(ballot_wait_s=0.11)
    with pytest.raises(AgentConfigError, match="ballot_wait_s"):
        AgentConfig(ballot_wait_s=True)
    with pytest.raises(AgentConfigError, match="frame_phase_s"):
        AgentConfig(frame_phase_s=0.1)
    with pytest.raises(AgentConfigError, match="invalid node id"):
        AgentCore("bad id", CONFIG, 0.0, keys=KEYS)


# ------------------------------------------------------------------------------------ own measurements


def test_own_measurements_should_become_reports_with_increasing_seq_and_skip_bad_values():
    core = make_core("1", now=10.0)
    good = [RangeMeasurement(9.95, "1", "2", 3.0), RangeMeasurement(9.96, "3", "1", 4.0)]
    bad = [
        RangeMeasurement(9.95, "1", "4", math.nan),
        RangeMeasurement(9.95, "1", "5", -1.0),
        RangeMeasurement(9.95, "1", "6", 5e3),
        RangeMeasurement(20.0, "1", "7", 2.0),  # stamped in the future
        RangeMeasurement(1.0, "1", "8", 2.0),  # too old to matter
        RangeMeasurement(9.95, "1", "1", 2.0),
    ]
    first = core.on_own_measurements(good + bad, 10.0)
    second = core.on_own_measurements(good, 10.1)
    assert isinstance(first, PublishRanges) and isinstance(second, PublishRanges)
    assert second.report.seq > first.report.seq
    assert [(m.peer, m.range_m) for m in first.report.measurements] == [("2", 3.0), ("3", 4.0)]
    assert decode(first.payload, RangeReport) == first.report
    assert core.counters["own.rejected"] == len(bad)
    assert core.on_own_measurements([RangeMeasurement(9.9, "4", "5", 1.0)], 10.2) is None
    assert core.counters["own.foreign"] == 1


# --------------------------------------------------------------------------------------- bad messages


def test_malformed_payloads_should_be_counted_by_reason_and_never_raise():
    core = make_core("1")
    key = KEYS.ranges("2")
    report = encode(RangeReport("2", 1, 0.0, (Measurement("3", 2.0, 0.0),)))
    ballot = ballot_bytes("2", 1)
    cases = {
        b"\xc1\xff garbage": "invalid.not_msgpack",
        msgpack.packb({"a": 1}): "invalid.bad_envelope",
        msgpack.packb([99, 1, []]): "invalid.unknown_type",
        msgpack.packb([1, 7, []]): "invalid.unsupported_version",
        msgpack.packb([1, 1, ["2", "seven", 0.0, []]]): "invalid.wrong_type",
        msgpack.packb([1, 1, ["2", 1, 0.0, [["3", -4.0, 0.0]]]]): "invalid.out_of_range",
        b"\x00" * (MAX_PAYLOAD_BYTES + 1): "invalid.oversize",
        ballot: "invalid.unexpected_type",
        report[:-3]: "invalid.not_msgpack",
    }
    for payload, counter in cases.items():
        before = core.counters.get(counter, 0)
        assert core.on_range_report(payload, key, 0.0) is None
        assert core.counters[counter] == before + 1, counter
    assert core.on_ballot(report, KEYS.ballot("2"), 0.0) is None
    assert core.counters["invalid.unexpected_type"] == 2
    assert core.on_range_report(report, key, 0.0) is not None  # the core still works
    assert core.counters["rx.ranges"] == 1


def test_stale_and_replayed_reports_should_be_dropped_and_counted():
    core = make_core("1")
    key = KEYS.ranges("2")

    def report(seq: int) -> bytes:
        return encode(RangeReport("2", seq, 1.0, (Measurement("3", 2.0, 1.0),)))

    assert core.on_range_report(report(5), key, 1.0) is not None
    assert core.on_range_report(report(5), key, 1.05) is None
    assert core.on_range_report(report(3), key, 1.1) is None
    assert core.on_range_report(report(6), key, 1.15) is not None
    assert core.counters["invalid.replayed"] == 1
    assert core.counters["invalid.stale"] == 1
    assert core.counters["rx.ranges"] == 2


def test_messages_whose_sender_does_not_match_their_key_should_be_dropped():
    core = make_core("1")
    join_all(core)
    spoofed = encode(RangeReport("3", 1, 0.0, (Measurement("4", 2.0, 0.0),)))
    assert core.on_range_report(spoofed, KEYS.ranges("2"), 0.0) is None
    assert core.on_ballot(ballot_bytes("3", 1, "4"), KEYS.ballot("2"), 0.0) is None
    assert core.counters["invalid.key_mismatch"] == 2
    foreign = SwarmKeys("other", "test/core/uwb")
    assert core.on_ballot(ballot_bytes("3", 1, "4"), foreign.ballot("3"), 0.0) is None
    assert core.on_ballot(ballot_bytes("3", 1, "4"), KEYS.ranges("3"), 0.0) is None
    assert core.counters["invalid.bad_key"] == 2
    assert core.tally.ballots(1) == {}


def test_measurements_far_in_the_future_should_not_block_a_pair():
    core = make_core("1", now=5.0)
    key = KEYS.ranges("2")
    report = RangeReport("2", 1, 5.0, (Measurement("3", 9.0, 500.0), Measurement("4", 2.0, 4.95)))
    core.on_range_report(encode(report), key, 5.0)
    assert core.counters["measurements.future"] == 1
    assert core.counters["rx.measurements"] == 1


# ----------------------------------------------------------------------------------------------- voting


def test_a_node_named_by_more_than_two_thirds_should_be_excluded_and_readmitted_after_clean_epochs():
    core = make_core("1")
    join_all(core)
    # epochs 1..2: five others name "4" (5 of its 7 eligible voters; "1" has no ranges and names nobody)
    for epoch in (1, 2):
        for voter in ("2", "3", "5", "6", "7"):
            core.on_ballot(ballot_bytes(voter, epoch, "4"), KEYS.ballot(voter), epoch * 0.1)
    actions = run_until(core, 0.2 + 0.095)
    verdicts = [a for a in actions if isinstance(a, VerdictReached)]
    own = [a for a in actions if isinstance(a, PublishBallot)]
    assert [b.ballot.epoch for b in own] == [0]  # naming nobody, unchanged: not published again yet
    assert own[0].ballot.suspects == () and core.counters["tx.ballots_unchanged"] == 2
    by_epoch = {v.verdict.epoch: v.verdict for v in verdicts}
    assert by_epoch[0].excluded == frozenset()
    assert by_epoch[1].newly_excluded == frozenset({"4"})
    assert core.excluded == frozenset({"4"})
    # epoch 3: the five stop naming "4" and send nothing after (their empty ballots stand): re-admitted at
    # the end of the second clean epoch (VotingConfig.readmit_after)
    for voter in ("2", "3", "5", "6", "7"):
        core.on_ballot(ballot_bytes(voter, 3), KEYS.ballot(voter), 0.3)
    actions = run_until(core, 0.6 + 0.021)  # epoch 5 closes at the next frame slot
    readmitted = [a.verdict.epoch for a in actions if isinstance(a, VerdictReached) and a.verdict.readmitted]
    assert readmitted == [4]
    assert core.excluded == frozenset()
    assert core.state(0.6).excluded == ()


@pytest.mark.parametrize(("wait", "excluded_by_epoch_1"), [(None, True), (0.06, False)])
def test_a_ballot_sent_late_in_the_period_should_count_unless_the_epoch_closed_before(
    wait, excluded_by_epoch_1
):
    # Epoch 1's frame slot is at 0.12 s; five peers' ballots naming "4" arrive at 0.19 s (peers that took
    # their frame late). By default the epoch closes at the next frame slot (0.22 s) and counts them; with
    # a 60 ms wait it closed at 0.18 s, they count as late and stand for epoch 2, a frame later.
    core = make_core("1", config=AgentConfig(frame=CONFIG.frame, ballot_wait_s=wait))
    join_all(core)
    actions = run_until(core, 0.19)
    for voter in ("2", "3", "5", "6", "7"):
        core.on_ballot(ballot_bytes(voter, 1, "4"), KEYS.ballot(voter), 0.19)
    actions += run_until(core, 0.33)
    verdicts = {a.verdict.epoch: a for a in actions if isinstance(a, VerdictReached)}
    assert ("4" in verdicts[1].verdict.excluded) is excluded_by_epoch_1
    assert "4" in verdicts[2].verdict.excluded
    late = core.counters.get("ballots.late", 0)
    if wait is None:
        assert verdicts[1].t == pytest.approx(0.22) and late == 0
    else:
        assert verdicts[1].t == pytest.approx(0.18) and late == 5


def test_an_unchanged_ballot_should_be_published_again_after_the_refresh_interval():
    core = make_core("1", config=AgentConfig(frame=CONFIG.frame, ballot_refresh_epochs=4))
    join_all(core)
    own = [a for a in run_until(core, 1.0 + 0.095) if isinstance(a, PublishBallot)]
    assert [b.ballot.epoch for b in own] == [0, 4, 8]
    assert core.counters["tx.ballots"] == 3 and core.counters["tx.ballots_unchanged"] == 8
    every = make_core("1", config=AgentConfig(frame=CONFIG.frame, ballot_refresh_epochs=1))
    assert len([a for a in run_until(every, 1.0 + 0.095) if isinstance(a, PublishBallot)]) == 11


@pytest.mark.parametrize("refresh", [0, True, 12])
def test_a_refresh_interval_the_standing_ballots_cannot_cover_should_be_refused(refresh):
    with pytest.raises(AgentConfigError, match="ballot_refresh_epochs"):
        AgentConfig(ballot_refresh_epochs=refresh, voting=VotingConfig(stand_epochs=10))


def test_a_lying_voter_should_not_exclude_an_honest_node():
    core = make_core("1")
    join_all(core)
    for epoch in range(1, 30):
        core.on_ballot(ballot_bytes("8", epoch, "3"), KEYS.ballot("8"), epoch * 0.1)
    run_until(core, 3.0)
    assert core.excluded == frozenset()
    assert core.counters["ballots.counted"] >= 28


def test_ballots_of_an_excluded_node_should_not_count():
    core = make_core("1")
    join_all(core)
    # exclude "8": everybody else names it in epoch 1
    for voter in ("2", "3", "4", "5", "6", "7"):
        core.on_ballot(ballot_bytes(voter, 1, "8"), KEYS.ballot(voter), 0.1)
    run_until(core, 0.2 + 0.021)  # epoch 1 closes at the next frame slot
    assert core.excluded == frozenset({"8"})
    # epoch 2: "8" keeps being named; "8" and four others name "3". Eligible voters for "3" are the six
    # non-excluded members other than "3": four votes are exactly two thirds (not enough), five would be.
    for voter in ("2", "4", "5", "6", "7"):
        names = ("8", "3") if voter in ("2", "4", "5", "6") else ("8",)
        core.on_ballot(ballot_bytes(voter, 2, *names), KEYS.ballot(voter), 0.2)
    core.on_ballot(ballot_bytes("8", 2, "3"), KEYS.ballot("8"), 0.2)
    run_until(core, 0.3 + 0.021)
    verdict = core.tally.last_verdict
    assert verdict is not None and verdict.epoch == 2
    assert verdict.support["3"] == (4, 6)
    assert core.excluded == frozenset({"8"})
    assert core.counters["ballots.excluded_voter"] == 1


def test_members_that_left_should_stop_voting_and_be_forgotten():
    core = make_core("1", config=AgentConfig(frame=CONFIG.frame, forget_after_s=1.0))
    join_all(core)
    report = RangeReport("5", 1, 0.0, (Measurement("6", 2.0, 0.0),))
    core.on_range_report(encode(report), KEYS.ranges("5"), 0.0)
    assert "5" in core.table.nodes
    core.on_member_left("5", 0.05)
    core.on_member_left("1", 0.05)  # never removes itself
    assert "5" not in core.members and "1" in core.members
    run_until(core, 2.0)
    assert "5" not in core.table.nodes
    assert core.counters["nodes.forgotten"] >= 1


# --------------------------------------------------------------------------------------------- schedule


def test_frames_should_run_once_per_slot_and_count_missed_slots():
    core = make_core("1", now=0.0)
    assert core.next_deadline() == pytest.approx(0.02)
    core.tick(0.03)
    core.tick(0.04)
    assert core.counters["frames"] == 1
    core.tick(0.551)  # slots 1..4 were missed
    assert core.counters["frames"] == 2
    assert core.counters["frames.missed"] == 4
    stats = core.state(0.6).frame_ms
    assert set(stats) >= {"median", "p99", "last"}


# ------------------------------------------------------------------------------ cores wired with bytes


class Wire:
    """Cores connected by passing each published payload to every other core."""

    def __init__(
        self,
        ids,
        faults: dict[str, float],
        seed: int = 0,
        drop: float = 0.0,
        config=CONFIG,
        prepare=False,
        heights: dict[str, float] | None = None,
    ):
        self.prepare = prepare
        """Run each tick as ``prepare`` then ``tick`` (as a shell with an estimate pool does)."""
        self.calls: list = []
        """The estimator calls ``prepare`` returned."""
        self.shared = SharedEstimates()
        self.cores = {n: make_core(n, estimator=self.shared, config=config) for n in ids}
        for core in self.cores.values():
            join_all(core, ids)
        self.faults = faults
        self.rng = np.random.default_rng(seed)
        self.drop = drop
        self.frames: dict[str, list[FrameDone]] = {n: [] for n in ids}
        self.round = 0
        self.heights = heights or {}
        """Antenna height of each raised node, metres: its ranges are measured in 3-D."""

    def broadcast(self, sender: str, action, now: float) -> None:
        for node, core in self.cores.items():
            if node == sender:
                continue
            if isinstance(action, PublishRanges):
                if self.rng.random() >= self.drop:
                    core.on_range_report(action.payload, KEYS.ranges(sender), now)
            elif isinstance(action, PublishBallot):
                core.on_ballot(action.payload, KEYS.ballot(sender), now)

    def ranging_round(self, t: float) -> None:
        """Every pair once, initiated by the lower id in even rounds and the higher one in odd rounds."""
        ids = tuple(self.cores)
        for node in ids:
            batch = []
            for peer in ids:
                if peer == node or ((node < peer) != (self.round % 2 == 0)):
                    continue
                i, j = IDS.index(node), IDS.index(peer)
                rise = self.heights.get(node, 0.0) - self.heights.get(peer, 0.0)
                d = float(np.hypot(np.linalg.norm(POSITIONS[i] - POSITIONS[j]), rise))
                d += self.faults.get(node, 0.0) + self.faults.get(peer, 0.0) + self.rng.normal(0, 0.07)
                batch.append(RangeMeasurement(t - 0.05, node, peer, d))
            action = self.cores[node].on_own_measurements(batch, t)
            if action is not None:
                self.broadcast(node, action, t)
        self.round += 1

    def step(self, until: float) -> None:
        """Rounds end at multiples of 0.1 s; frames and epoch closes run at each core's deadlines."""
        while True:
            deadline = min(c.next_deadline() for c in self.cores.values())
            next_round = (self.round + 1) * 0.1
            if min(deadline, next_round) > until:
                return
            if next_round <= deadline:
                self.ranging_round(next_round)
                continue
            for node, core in self.cores.items():
                if core.next_deadline() <= deadline:
                    actions = []
                    if self.prepare:
                        actions, call = core.prepare(deadline)
                        self.calls.append(call)
                    for action in [*actions, *core.tick(deadline)]:
                        if isinstance(action, FrameDone):
                            self.frames[node].append(action)
                        else:
                            self.broadcast(node, action, deadline)


def test_wired_cores_should_agree_on_a_biased_node_place_the_others_without_it_and_readmit_it():
    wire = Wire(IDS, faults={})
    wire.step(1.0)
    assert all(core.excluded == frozenset() for core in wire.cores.values())
    wire.faults = {"3": 1.2}
    wire.step(1.4)
    honest = [n for n in IDS if n != "3"]
    assert all(wire.cores[n].excluded == frozenset({"3"}) for n in honest)
    record = wire.cores["1"].last_record
    assert record is not None and record.excluded == ("3",)
    names = [n for n in honest if n in record.positions]
    est = np.array([record.positions[n] for n in names])
    truth = POSITIONS[[IDS.index(n) for n in names]]
    assert len(names) == 7
    assert float(np.sqrt(np.mean(aligned_errors(est, truth) ** 2))) < 0.15
    wire.faults = {}
    wire.step(2.5)
    assert all(core.excluded == frozenset() for core in wire.cores.values())
    state = decode(encode(wire.cores["2"].state(2.5)), AgentState)
    assert state.members == IDS and state.counters["verdict.readmitted"] == 1
    assert wire.shared.hits > wire.shared.misses  # honest cores share identical frames


@pytest.mark.parametrize("evidence", [None, EvidenceConfig()], ids=["one frame", "evidence over frames"])
def test_wired_cores_told_the_antenna_heights_should_place_a_raised_module_in_the_plane(evidence):
    raised = {"1": 1.5}  # a corner node, 3.2-10.1 m from the others: its links read 0.11-0.33 m long
    errors = {}
    for told in (False, True):
        frame = FrameConfig(
            estimator=EstimatorConfig(sigma=0.07), evidence=evidence, antenna_heights=raised if told else ()
        )
        wire = Wire(IDS, faults={}, seed=3, config=AgentConfig(frame=frame), heights=raised)
        wire.step(1.5)
        record = wire.cores["1"].last_record
        assert record is not None and "1" in record.positions
        est = np.array([record.positions[n] for n in IDS])
        errors[told] = float(np.sqrt(np.mean(aligned_errors(est, POSITIONS) ** 2)))
        if told:
            assert all(core.excluded == frozenset() for core in wire.cores.values())
    assert errors[True] < 0.05 and errors[False] > 0.06  # (0.042 against 0.071 m RMS)


def _frame_bits(done: FrameDone) -> tuple:
    e = done.estimate
    return (done.t, done.epoch, e.ids, e.positions.tobytes(), e.excluded, np.asarray(e.scores).tobytes(),
            e.sigma, e.links, tuple(sorted(e.biases.items())), done.record)  # fmt: skip


EVIDENCE_CONFIG = AgentConfig(
    frame=FrameConfig(estimator=EstimatorConfig(sigma=0.07), evidence=EvidenceConfig())
)


@pytest.mark.slow
@pytest.mark.parametrize("config", [CONFIG, EVIDENCE_CONFIG], ids=["one frame", "evidence over frames"])
def test_a_frame_prepared_then_ticked_should_be_the_frame_ticked_at_once(config):
    runs = {}
    for prepare in (False, True):
        wire = Wire(IDS, faults={}, seed=5, prepare=prepare, config=config)
        wire.step(0.8)
        wire.faults = {"3": 1.2}
        wire.step(1.6)
        wire.faults = {}
        wire.step(2.4)
        runs[prepare] = wire
    once, prepared = runs[False], runs[True]
    for node in IDS:
        assert [_frame_bits(d) for d in prepared.frames[node]] == [_frame_bits(d) for d in once.frames[node]]
        assert prepared.cores[node].counters == once.cores[node].counters
    assert any(prepared.cores[n].counters.get("verdict.excluded") for n in IDS)  # the fault was excluded
    calls = [c for c in prepared.calls if c is not None]
    assert len(calls) > len(IDS) * 10 and {c.ids for c in calls} == {IDS}
    assert all(c.init is not None for c in calls[len(IDS) :])  # warm starts after the first frame
    assert all((c.evidence is not None) == (config is EVIDENCE_CONFIG) for c in calls)
    assert prepared.shared.misses == once.shared.misses  # the calls are what the frames estimated


def test_messages_between_prepare_and_tick_should_count_for_the_next_frame():
    cores = {}
    for prepare in (False, True):
        core = make_core("1")
        join_all(core)
        cores[prepare] = core
    rng = np.random.default_rng(8)

    def report(node: str, seq: int, t: float, bias: float = 0.0) -> bytes:
        i = IDS.index(node)
        ms = tuple(
            Measurement(p, float(np.linalg.norm(POSITIONS[i] - POSITIONS[IDS.index(p)]) + bias), t - 0.01)
            for p in IDS
            if p != node
        )
        return encode(RangeReport(node, seq, t, ms))

    for k in range(1, 4):
        t = 0.1 * k
        for node in IDS[1:]:
            payload = report(node, k, t, float(rng.normal(0, 0.05)))
            for core in cores.values():
                core.on_range_report(payload, KEYS.ranges(node), t)
        for core in cores.values():
            run_until(core, t)
    deadline = cores[False].next_deadline()
    late = report("3", 9, deadline, bias=1.5)
    frames = {}
    for prepare, core in cores.items():
        if prepare:
            _, call = core.prepare(deadline)
            assert call is not None and call.ids == IDS
            assert core.on_range_report(late, KEYS.ranges("3"), deadline) is not None
            frames[prepare] = [a for a in core.tick(deadline + 0.05) if isinstance(a, FrameDone)]
        else:
            frames[prepare] = [a for a in core.tick(deadline) if isinstance(a, FrameDone)]
            assert core.on_range_report(late, KEYS.ranges("3"), deadline) is not None
    assert len(frames[True]) == len(frames[False]) == 1
    assert _frame_bits(frames[True][0]) == _frame_bits(frames[False][0])
    following = {
        p: [a for a in c.tick(c.next_deadline()) if isinstance(a, FrameDone)] for p, c in cores.items()
    }
    assert _frame_bits(following[True][0]) == _frame_bits(following[False][0])
    assert not np.array_equal(following[True][0].estimate.positions, frames[True][0].estimate.positions)


@pytest.mark.slow
def test_wired_cores_with_evidence_over_frames_should_agree_on_a_small_bias_and_readmit_it():
    """0.3 m on a corner node, which no single frame shows (per-frame cores never agree on it in this run):
    each agent's own sequential test sees a step on all the node's links at once within a few frames, the
    ballots agree, and the step back at the end re-admits the node."""
    config = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=0.07), evidence=EvidenceConfig()))
    assert config.hold_frames == 1  # the detector's own hysteresis replaces the ballot hold
    wire = Wire(IDS, faults={}, seed=3, config=config)
    wire.step(2.0)
    assert all(core.excluded == frozenset() for core in wire.cores.values())
    honest = [n for n in IDS if n != "4"]
    wire.faults = {"4": 0.3}
    onset = 2.0
    agreed = None
    while agreed is None and wire.round * 0.1 < onset + 1.0:
        wire.step((wire.round + 1) * 0.1 + 1e-9)  # the next round
        if all(wire.cores[n].excluded == frozenset({"4"}) for n in honest):
            agreed = wire.round * 0.1
    assert agreed is not None and agreed - onset <= 0.35  # within 3 frame slots of the onset
    wire.step(4.0)
    assert all(wire.cores[n].excluded == frozenset({"4"}) for n in honest)
    wire.faults = {}
    wire.step(5.5)
    assert all(core.excluded == frozenset() for core in wire.cores.values())
    assert all(core.counters["verdict.excluded"] == 1 for core in wire.cores.values())
    # agents with the same frame and alarms share its estimate and its evidence; detectors stay their own
    assert wire.shared.hits > 4 * wire.shared.misses
