"""A swarm split over worker processes: the same world in every process, agreement across processes over
Zenoh on loopback, and a clear error when a worker dies."""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import signal
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import pytest
from test_agents_zenoh import BIAS_M, SIGMA, assert_no_honest_exclusion, fault_scenario

from agent.cli import main
from agent.estimation import EstimatorConfig
from agent.sources import MonotonicClock
from agent.tracker import FrameConfig
from firmware.faults import ReplyTimingFault
from protocol.logs import read_frames
from sim_harness.scenarios import Scenario, build, get_scenario
from sim_harness.sim_source import SimulatedWorld
from sim_harness.swarm import SwarmError, swarm_agent_config
from sim_harness.swarm_processes import ProcessSwarm, split_agents


def measured_rounds(scenario, seed: int, t0: float, rounds: int) -> list[tuple]:
    """Every measurement and true position of the first ``rounds`` rounds of a world started at clock time
    ``t0``, built as a swarm's worker builds it (run in a fresh process by the test)."""
    built = build(scenario, seed)
    world = SimulatedWorld(
        built.world,
        built.radio,
        MonotonicClock(),
        round_rate_hz=scenario.round_rate_hz,
        world_time=lambda t: t - t0,
    )
    for node in built.world.ids:
        world.source(node)
    world.start_at(t0)
    rate = scenario.round_rate_hz
    first = round(t0 * rate)
    out: list[tuple] = []
    for k in range(first, first + rounds):
        start = k / rate
        out.extend((m.t, m.src, m.dst, m.range_m) for m in world.deliver(start))
        positions = built.world.positions(start - t0)
        out.extend((start, node, *map(float, positions[node])) for node in built.world.ids)
    return out


@pytest.mark.slow
def test_simulated_radio_should_measure_bit_identical_rounds_in_two_processes():
    # paper-like: NLOS, dropouts and a random fault plan, so every random stream of the radio is exercised
    scenario = replace(get_scenario("paper-like"), duration_s=10.0)
    t0 = 1234.5
    here = measured_rounds(scenario, 5, t0, 60)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        there = pool.submit(measured_rounds, scenario, 5, t0, 60).result(timeout=60)
    assert len(here) > 60 * 20
    assert there == here  # exact float equality, measurement by measurement
    other_seed = measured_rounds(scenario, 6, t0, 5)
    assert other_seed[:20] != here[:20]


def test_agents_should_split_into_contiguous_groups_of_nearly_equal_size():
    ids = tuple(str(k) for k in range(1, 12))
    groups = split_agents(ids, 3)
    assert [len(g) for g in groups] == [4, 4, 3]
    assert sum(groups, ()) == ids
    with pytest.raises(SwarmError, match="at most one process per agent"):
        split_agents(ids[:2], 3)


PERIOD_S = 0.2
"""Frame period (and ranging round) of the multi-process test. Each worker estimates every frame of the
swarm for its agents (the shared frames of a process are not shared across processes), and a frame whose
estimator weighs a fault costs about 40 ms on one of this machine's two cores; measured with 2 x 4 agents
at 10 Hz on the loaded machine, 77 of 800 frame slots were missed and one onset was not agreed on, against
no missed slot at 5 Hz. The phase and ballot wait leave cross-process ballots 120 ms to arrive."""


@pytest.mark.slow
async def test_two_processes_should_agree_on_faults_and_step_the_same_world(key_prefix):
    scenario = fault_scenario(seed=12, onsets=3, on_s=1.5, off_s=1.2, n_nodes=8, round_rate_hz=1 / PERIOD_S)
    config = swarm_agent_config(
        frame=FrameConfig(period_s=PERIOD_S, estimator=EstimatorConfig(sigma=SIGMA)),
        frame_phase_s=0.04,
        ballot_wait_s=0.12,
    )
    async with ProcessSwarm(
        scenario, seed=12, processes=2, prefix=key_prefix, config=config, all_frames=True, tick_s=None
    ) as swarm:
        assert [len(g) for g in swarm.groups] == [4, 4]
        await swarm.run()
        outcomes = swarm.outcomes()
        results = swarm.results
        counters = swarm.agent_counters()
    assert swarm.exit_codes == [0, 0]  # both workers closed their sessions and exited on their own
    assert len(results) == 2
    assert set(counters) == set(scenario.ids)
    # every agent heard every other agent, across the process boundary
    for node, c in counters.items():
        assert c.get("members.joined", 0) >= 7, (node, c)
        assert c.get("rx.ranges", 0) > 0 and c.get("frames", 0) > 0, (node, c)
    # both workers stepped the same world: bit-identical measurements and truth
    first, second = (r.recording for r in results)
    assert first is not None and second is not None
    assert len(first.ranges) > 100
    assert first.ranges == second.ranges
    assert first.truth == second.truth
    # the swarm agreed on each fault, quickly, and let the node back in once it cleared
    assert len(outcomes) == 3
    frames = [o.latency_frames for o in outcomes]
    assert all(n is not None and n <= 3 for n in frames), f"frames to agreement: {frames}"
    assert all(o.readmit_s is not None for o in outcomes), [o.readmit_s for o in outcomes]
    assert_no_honest_exclusion(swarm)
    assert {d.agent for d in swarm.decisions} >= set(swarm.honest_agents())  # from both workers


@pytest.mark.slow
async def test_a_dead_worker_should_be_named_and_the_others_stopped(key_prefix):
    scenario = Scenario(name="procs-kill", description="test", n_nodes=4, duration_s=30.0)
    swarm = ProcessSwarm(scenario, seed=1, processes=2, prefix=key_prefix, record=False, tick_s=None)
    async with swarm:
        pids = swarm.worker_pids
        run = asyncio.create_task(swarm.run())
        await asyncio.sleep(1.0)
        os.kill(pids[1], signal.SIGKILL)
        with pytest.raises(SwarmError, match=r"worker 1 \(agents 3,4, pid \d+\) failed with exit code -9"):
            await asyncio.wait_for(run, timeout=10.0)
    # the surviving worker closed its sessions and exited on its own
    assert swarm.exit_codes == [0, -signal.SIGKILL]


@pytest.mark.slow
async def test_an_interrupted_worker_should_report_what_it_ran_and_close_its_sessions(key_prefix):
    scenario = Scenario(name="procs-sigint", description="test", n_nodes=4, duration_s=4.0)
    async with ProcessSwarm(scenario, seed=1, processes=2, prefix=key_prefix, tick_s=None) as swarm:
        run = asyncio.create_task(swarm.run())
        await asyncio.sleep(1.5)
        os.kill(swarm.worker_pids[1], signal.SIGINT)  # as Ctrl-C in a terminal would
        await asyncio.wait_for(run, timeout=20.0)
        assert len(swarm.results) == 2  # both workers reported what they ran
        frames = {node: c.get("frames", 0) for node, c in swarm.agent_counters().items()}
    assert swarm.exit_codes == [0, 0]
    # the interrupted worker stopped early and still reported
    assert 0 < frames["3"] < frames["1"] and 0 < frames["4"] < frames["2"]


def test_a_fault_injected_in_a_worker_should_match_the_parents_onsets():
    scenario = Scenario(
        name="procs-onsets",
        description="test",
        n_nodes=6,
        duration_s=5.0,
        faults=(ReplyTimingFault("2", BIAS_M, start_s=1.0, end_s=2.0),),
    )
    swarm = ProcessSwarm(scenario, seed=0, processes=2)
    swarm.t_start = 100.0
    swarm.t_end = 105.0
    (onset,) = swarm.onsets()
    assert (onset.node, onset.t, onset.end) == ("2", 101.0, 102.0)
    assert swarm.honest_agents(101.5) == ("1", "3", "4", "5", "6")


@pytest.mark.slow
def test_sim_should_run_its_agents_in_worker_processes_and_write_a_scoreable_run(
    tmp_path, capsys, key_prefix
):
    out = tmp_path / "run"
    args = ["sim", "--scenario", "nominal", "--agents", "4", "--duration", "3", "--seed", "2"]
    code = main([*args, "--processes", "2", "--out", str(out), "--prefix", key_prefix])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "4 agents in 2 worker processes" in printed
    for name in ("ranges.csv", "truth.csv", "labels.csv", "meta.json", "frames.jsonl"):
        assert (out / name).stat().st_size > 0, name
    assert len(read_frames(out / "frames.jsonl")) >= 20
    assert "Nominal frames: false alarms 0/" in printed
    assert main([*args, "--processes", "5", "--out", str(out)]) == 2
    assert "more than the 4 agents" in capsys.readouterr().err
