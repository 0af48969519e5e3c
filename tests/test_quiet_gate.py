"""The quiet-frame gate (:attr:`agent.tracker.FrameConfig.quiet_gate`) changes no decision.

On a quiet frame (:meth:`agent.estimation.temporal.EvidenceDetector.quiet`) whose fault-free fit could not
put an exact node-bias test beyond the level threshold (:func:`agent.estimation.pipeline.probes_could_reach`),
the estimator skips the probes of a clean-looking frame. Replays of the scenarios with the gate and without
it must exclude the same nodes in every frame.

Every scenario of the table, seeds 0 and 1, each cut to its first 20 s: the detector's warm-up (64
frames, before which the gate never applies) ends at 6.4 s and the first node fault of every faulty run
starts at 6-7 s, so each run holds gated quiet frames, an onset, alarmed frames and a release (single-link
and nominal-nlos hold no node fault: quiet frames and NLOS). Over the full-length runs (9982 frames) the
gate changed no frame either; the cut keeps the test to a minute or two.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

import agent.estimation.pipeline as pipeline
from agent.cli import default_frame_config
from firmware.faults import ReplyTimingFault
from sim_harness.evidence_study import frame_config, replay_result, sweep_scenario
from sim_harness.scenarios import get_scenario
from sim_harness.simulate import simulate

SCENARIOS = (
    "paper-like",
    "negative-bias",
    "two-faults",
    "dropouts",
    "subtle-bias",
    "drifting",
    "nominal-nlos",
    "single-link",
    "swarm-16",
)
SEEDS = (0, 1)
DURATION_S = 20.0

DIFFERENCES: dict[tuple[str, int], tuple[float, ...]] = {}
"""Frames (scenario, seed) -> times whose excluded sets may differ with the gate, each explained here.
None so far."""


def _replay(
    result, gate: bool, counter: list[int], monkeypatch, base=None
) -> list[tuple[float, tuple[str, ...]]]:
    probes = pipeline._probes

    def counted(*args, **kwargs):
        counter[0] += 1
        return probes(*args, **kwargs)

    monkeypatch.setattr(pipeline, "_probes", counted)
    config = replace(base or default_frame_config(), quiet_gate=gate)
    frames = replay_result(result, config)
    monkeypatch.setattr(pipeline, "_probes", probes)
    return [(f.t, tuple(sorted(f.excluded))) for f in frames]


@pytest.mark.slow
def test_the_quiet_gate_should_leave_every_frames_excluded_set_as_it_is(monkeypatch) -> None:
    probed = {True: [0], False: [0]}
    excluded_frames = 0
    for name in SCENARIOS:
        scenario = replace(get_scenario(name), duration_s=DURATION_S)
        for seed in SEEDS:
            result = simulate(scenario, seed)
            gated = _replay(result, True, probed[True], monkeypatch)
            plain = _replay(result, False, probed[False], monkeypatch)
            assert [t for t, _ in gated] == [t for t, _ in plain]
            differing = tuple(t for (t, a), (_, b) in zip(gated, plain, strict=True) if a != b)
            assert set(differing) <= set(DIFFERENCES.get((name, seed), ())), (name, seed, differing)
            excluded_frames += sum(1 for _, a in plain if a)
    # the runs hold faults the detector judged, and the gate skipped the probes of many frames (in one run:
    # 1415 frames probed with the gate, 1886 without; the rest are faulty, alarmed, settling or warm-up)
    assert excluded_frames > 100
    assert probed[True][0] < 0.85 * probed[False][0], probed


def test_a_fault_in_the_detectors_first_seconds_should_be_judged_as_without_the_gate(monkeypatch) -> None:
    # Node 4 ranges 0.6 m long from 1.5 s to 4.5 s, the noise given. The detector's first frames start cold
    # and their probes' biases stand among the recent tests that tell the end of a fault from a new one:
    # gated from the second frame on, the onset was taken for the end of a fault and never alarmed. The
    # gate waits until the detector has judged a full longest level window of frames.
    scenario = replace(
        sweep_scenario(0.6, "4", 7.0), faults=(ReplyTimingFault("4", 0.6, start_s=1.5, end_s=4.5),)
    )
    result = simulate(scenario, 7)
    counter = [0]
    gated = _replay(result, True, counter, monkeypatch, frame_config("temporal"))
    plain = _replay(result, False, counter, monkeypatch, frame_config("temporal"))
    assert gated == plain
    assert any("4" in excluded for t, excluded in gated if 2.0 <= t <= 4.0)
