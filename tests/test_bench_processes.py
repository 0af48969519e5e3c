"""The labels of ``bench processes``: the faults of the world every agent process simulates, as it loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.sources import SourceContext
from sim_harness.bench_processes import Sample, fault_windows, sample_numbers, scenario_faults
from sim_harness.sim_source import looped_time, sim_source


class _Clock:
    def __init__(self, t: float) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t: float) -> None:  # pragma: no cover - never awaited here
        self.t = t


def test_the_looped_world_turns_back_at_either_end_and_never_jumps():
    assert [looped_time(t, 60.0) for t in (0.0, 59.0, 60.0, 61.0, 119.0, 121.0, -1.0)] == [
        0.0, 59.0, 60.0, 59.0, 1.0, 1.0, 1.0
    ]  # fmt: skip
    times = np.arange(-130.0, 250.0, 0.05)
    world = np.array([looped_time(t, 60.0) for t in times])
    assert world.min() >= 0.0 and world.max() <= 60.0
    assert np.abs(np.diff(world)).max() <= 0.05 + 1e-9


def test_windows_follow_the_loop_and_are_clipped_to_a_pass():
    faults = [(5.0, 8.0, "3"), (55.0, 70.0, "8"), (-2.0, 1.0, "2")]
    windows = fault_windows(faults, 60.0, -3.0, 66.0)
    assert windows == [
        (-1.0, 0.0, "2"),  # before 0 the first pass mirrored: world time 1..0
        (0.0, 1.0, "2"),
        (5.0, 8.0, "3"),
        (55.0, 60.0, "8"),
        (60.0, 65.0, "8"),  # the backward pass: world time 60..55
    ]
    for a, b, node in windows:
        for t in np.linspace(a, b, 7)[1:-1]:
            wt = looped_time(t, 60.0)
            assert any(max(0.0, s) <= wt <= min(60.0, e) and n == node for s, e, n in faults), (t, node)


def test_samples_scored_against_the_repeated_windows():
    windows = fault_windows([(1.0, 3.0, "4")], 10.0, 0.0, 20.0)
    assert windows == [(1.0, 3.0, "4"), (17.0, 19.0, "4")]
    agents = ("1", "2")

    def faulty_at(t: float) -> frozenset[str]:
        return frozenset(node for a, b, node in windows if a <= t < b)

    samples = [
        Sample(2.0, "1", ("4",), ("4",)),  # right, first pass
        Sample(18.0, "1", ("4",), ()),  # right, the backward pass
        Sample(18.0, "2", ("4",), ()),
        Sample(15.0, "2", ("4",), ("4",)),  # before the fault of the backward pass: honest exclusion
    ]
    verdict, ballot, n_faults, agreed = sample_numbers(samples, faulty_at, windows, agents)
    assert n_faults == 2
    assert agreed == 1  # only the second episode was named by both agents
    assert verdict == pytest.approx(25.0)
    assert ballot == pytest.approx(25.0)


@pytest.mark.parametrize("scenario", ["paper-like"])
def test_labels_name_the_node_whose_ranges_the_agents_sim_source_biases(scenario):
    """The node the bench labels faulty at a wall time is the one whose simulated ranges read long, through
    the world's loop (an agent's sim source as ``uwb-swarm agent --source sim`` builds it)."""
    n, t0 = 8, 1000.0
    faults, period = scenario_faults(scenario, n)
    assert faults, "the scenario draws node faults"
    clock = _Clock(t0)
    options = {"scenario": scenario, "nodes": n, "seed": 0, "t0": t0}
    source = sim_source("", SourceContext(node="1", clock=clock, options=options))
    seen: list[tuple[float, frozenset[str]]] = []

    def observer(start, positions, measured):
        bias: dict[str, list[float]] = {}
        for m in measured:
            true = float(np.linalg.norm(positions[m.src] - positions[m.dst]))
            for node in (m.src, m.dst):
                bias.setdefault(node, []).append(m.range_m - true)
        medians = {node: float(np.median(v)) for node, v in bias.items()}
        seen.append((start - t0, frozenset(k for k, v in medians.items() if v > 0.25)))

    source.world.add_observer(observer)
    windows = fault_windows(faults, period, 0.0, 2 * period)
    long_windows = [w for w in windows if w[1] - w[0] >= 1.0]
    assert len(long_windows) >= 2 * len(faults) - 2
    for a, b, node in long_windows:
        for t in (a + 0.3, (a + b) / 2, b - 0.3):
            source.world.deliver(t0 + t)
            assert node in seen[-1][1], (t, node, seen[-1][1])
    # between faults no node reads long by a node fault's size
    times = np.arange(0.25, 2 * period, 0.5)
    quiet = [t for t in times if not any(a - 0.2 <= t < b + 0.2 for a, b, _ in windows)]
    for t in quiet[::4]:
        source.world.deliver(t0 + t)
        assert not (seen[-1][1] - {"5"}), (t, seen[-1][1])  # node 5's links have NLOS in paper-like


def test_label_rows_become_one_window_per_node_and_episode():
    from sim_harness.bench_processes import label_windows

    labels = [
        (0.0, frozenset()),
        (2.0, frozenset({"3"})),
        (4.0, frozenset({"3", "5"})),
        (5.0, frozenset({"5"})),
        (7.0, frozenset()),
        (9.0, frozenset({"2"})),
    ]
    assert label_windows(labels, 12.0) == [(2.0, 5.0, "3"), (4.0, 7.0, "5"), (9.0, 12.0, "2")]
    assert label_windows([], 3.0) == []


def test_bench_swarm_runs_agents_one_per_process_at_8_and_16():
    from sim_harness.bench_swarm import process_configurations

    assert process_configurations((8, 16, 32)) == [8, 16]
    assert process_configurations((32,)) == []


@pytest.mark.slow
def test_agent_processes_fed_by_one_replayed_log_run_frames_and_report_their_cost():
    """Four real ``uwb-swarm agent`` processes on loopback, each playing one simulated log
    (``--source replay:FILE?at=T&own=1``), measured for 10 s."""
    from sim_harness.bench_processes import run_one

    row = run_one("nominal", 4, 100, source="replay")
    assert row.source == "replay" and row.agents == 4
    assert row.samples > 0 and row.frames > 0
    assert row.cpu_total > 0 and row.cpu_ms_per_frame > 0 and row.rss_mb > 0
    assert math.isfinite(row.rss_growth_mb_min)
    assert row.faults == 0  # nominal: every exclusion would be an honest one
