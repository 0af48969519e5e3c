"""Estimates computed in worker processes (:mod:`sim_harness.estimate_pool`): the same results as on the loop,
one computation per call however many agents ask, failures left to the frame, no worker left running."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from agent.core import EstimateCall
from agent.estimation import EstimatorConfig
from agent.tracker import estimate_frame
from sim_harness.estimate_pool import EstimatePool
from sim_harness.shared_estimates import SharedEstimates
from sim_harness.swarm import Swarm
from tests.test_agents_zenoh import BIAS_M, fault_scenario, paced_config

IDS = tuple(str(i) for i in range(1, 9))


def biased_call(seed: int, init: bool = True) -> EstimateCall:
    """A frame of eight robots with node "3" reading 1 m long, warm-started near the truth."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0.0, 9.0, (8, 2))
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.triu(rng.normal(0, 0.07, (8, 8)), 1)
    dist = np.triu(dist, 1) + np.triu(dist, 1).T
    dist[2, :] += 1.0
    dist[:, 2] += 1.0
    np.fill_diagonal(dist, 0.0)
    start = xy + rng.normal(0, 0.05, xy.shape) if init else None
    return EstimateCall(dist, IDS, EstimatorConfig(sigma=0.07), start, ())


def bits(e) -> tuple:
    return (
        e.ids,
        e.positions.tobytes(),
        e.excluded,
        np.asarray(e.scores).tobytes(),
        e.sigma,
        e.offset,
        e.links,
    )


@pytest.mark.slow
async def test_a_pool_estimate_should_be_the_one_computed_on_the_loop_and_computed_once():
    shared = SharedEstimates()
    async with EstimatePool(shared) as pool:
        call = biased_call(1)
        first = pool.prefetch(call)
        assert first is not None and pool.prefetch(call) is first  # a second agent waits for the same
        await asyncio.wait([first])
        assert pool.prefetch(call) is None  # held now
        got = shared(call.dist, call.ids, call.config, call.init, call.exclude)
        assert shared.hits == 1 and shared.misses == 1 and pool.computed == 1 and pool.cpu_s > 0
        expected = estimate_frame(call.dist, call.ids, call.config, call.init, call.exclude)
        assert bits(got) == bits(expected) and got.excluded == ("3",)
        cold = biased_call(2, init=False)
        landing = pool.prefetch(cold)
        assert landing is not None
        await asyncio.wait([landing])
        assert bits(shared(cold.dist, cold.ids, cold.config, None, ())) == bits(
            estimate_frame(cold.dist, cold.ids, cold.config, None, ())
        )


@pytest.mark.slow
async def test_a_failing_estimate_should_leave_nothing_held_and_the_pool_usable():
    shared = SharedEstimates()
    async with EstimatePool(shared) as pool:
        good = biased_call(3)
        bad = EstimateCall(good.dist[:3, :3], IDS, good.config, None, ())  # 8 ids, a 3 x 3 matrix
        landing = pool.prefetch(bad)
        assert landing is not None
        await asyncio.wait([landing])
        assert pool.failed == 1 and not shared.holds(shared.key(bad.dist, bad.ids, bad.config, None, ()))
        landing = pool.prefetch(good)
        await asyncio.wait([landing])
        assert pool.computed == 1 and pool.prefetch(good) is None


@pytest.mark.slow
async def test_a_dead_worker_should_leave_the_estimates_to_the_loop(caplog):
    shared = SharedEstimates()
    async with EstimatePool(shared) as pool:
        (worker,) = pool._executor._processes.values()
        worker.kill()
        await asyncio.to_thread(worker.join, 10.0)
        call = biased_call(5)
        landing = pool.prefetch(call)
        if landing is not None:  # the pool may notice the death only when the work fails
            await asyncio.wait([landing])
        assert pool.failed == 1 and pool.computed == 0 and not shared.holds(shared.key(*_args(call)))
        assert "estimated on the event loop" in caplog.text
        assert shared(*_args(call)).excluded == ("3",)  # the frame computes on its own
        assert shared.misses == 1


def _args(call: EstimateCall) -> tuple:
    return call.dist, call.ids, call.config, call.init, call.exclude


@pytest.mark.slow
async def test_a_closed_pool_should_leave_no_worker_running_and_compute_nothing():
    pool = EstimatePool(SharedEstimates(), workers=2)
    await pool.start()
    processes = list(pool._executor._processes.values())
    assert len(processes) == 2 and all(p.is_alive() for p in processes)
    await pool.close()
    assert not any(p.is_alive() for p in processes)
    assert pool.prefetch(biased_call(4)) is None
    with pytest.raises(ValueError, match="workers"):
        EstimatePool(SharedEstimates(), workers=0)


@pytest.mark.slow
@pytest.mark.flaky(reruns=2, reruns_delay=1)
async def test_agents_with_an_estimate_pool_should_agree_within_three_frames_on_the_pool_estimates(
    key_prefix,
):
    period = 0.1
    scenario = fault_scenario(seed=12, onsets=3, on_s=1.6, off_s=1.4, round_rate_hz=1.0 / period)
    config = paced_config(period, 0.02, None)
    async with Swarm(
        scenario,
        seed=12,
        prefix=key_prefix,
        config=config,
        record=False,
        share_session=True,
        estimate_workers=1,
    ) as swarm:
        await swarm.run()
        outcomes = swarm.outcomes()
        assert all(a.failure is None for a in swarm.agents.values())
        pool, shared = swarm.pool, swarm.shared
        assert pool is not None and shared is not None
        processes = list(pool._executor._processes.values())
    assert not any(p.is_alive() for p in processes)  # closed with the swarm
    frames = [o.latency_frames for o in outcomes]
    assert len(outcomes) == 3 and all(n is not None and n <= 3 for n in frames), frames
    assert all(o.onset.bias_m == BIAS_M for o in outcomes)
    # every estimate was computed by the worker; the agents found them all in memory
    assert pool.failed == 0 and pool.computed == shared.misses > 0 and shared.hits > 4 * shared.misses
    assert swarm.cpu_s > pool.cpu_s > 0
    with pytest.raises(Exception, match="estimate_workers"):
        Swarm(scenario, seed=12, prefix=key_prefix, share_estimates=False, estimate_workers=1)


@pytest.mark.slow
def test_sim_should_run_with_an_estimate_worker_and_refuse_it_with_worker_processes(
    tmp_path, capsys, key_prefix
):
    from agent.cli import main
    from protocol.logs import read_frames

    out = tmp_path / "run"
    args = ["sim", "--scenario", "nominal", "--agents", "4", "--duration", "3", "--seed", "2"]
    code = main([*args, "--estimate-workers", "1", "--out", str(out), "--prefix", key_prefix])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert len(read_frames(out / "frames.jsonl")) >= 20 and "Nominal frames: false alarms 0/" in printed
    assert main([*args, "--estimate-workers", "1", "--processes", "2", "--out", str(out)]) == 2
    assert "--estimate-workers" in capsys.readouterr().err


@pytest.mark.slow
def test_a_prepared_frame_with_evidence_should_find_its_estimate_and_evidence_held():
    """What a frame with evidence over frames computes, computed ahead by the worker's function: the frame
    then computes nothing but its detector update, and every frame equals the one computed in place."""
    from agent.estimation.temporal import EvidenceConfig
    from agent.tracker import FrameConfig, FrameEstimator
    from sim_harness.estimate_pool import _timed_estimate

    config = FrameConfig(estimator=EstimatorConfig(sigma=0.07), evidence=EvidenceConfig())
    shared = SharedEstimates()
    ahead = FrameEstimator(config, estimator=shared, evidence=shared.frame_evidence)
    alone = FrameEstimator(config)
    rng = np.random.default_rng(9)
    xy = rng.uniform(0.0, 9.0, (8, 2))
    alarms = 0
    for k in range(40):
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.triu(rng.normal(0, 0.07, (8, 8)), 1)
        dist = np.triu(dist, 1) + np.triu(dist, 1).T
        if 15 <= k < 30:  # node "3" reads 0.4 m long: alarmed over frames, then released
            dist[2, :] += 0.4
            dist[:, 2] += 0.4
        np.fill_diagonal(dist, 0.0)
        call = ahead.prepare(IDS, (), dist)
        assert call is not None and call.evidence is not None
        estimate, arguments, evidence, _ = _timed_estimate(call)
        shared.hold(shared.key(call.dist, call.ids, call.config, call.init, call.exclude), estimate)
        if evidence is not None:
            shared.hold(shared.evidence_key(*arguments[0], **arguments[1]), evidence)
        computed = shared.misses
        got = ahead.frame(0.1 * k, IDS, dist=dist)
        assert shared.misses == computed, k  # both found in memory
        expected = alone.frame(0.1 * k, IDS, dist=dist)
        assert bits(got) == bits(expected) and got.biases == expected.biases, k
        alarms += "3" in got.excluded
    assert alarms >= 5


@pytest.mark.slow
def test_a_script_that_starts_workers_unguarded_should_get_a_clear_error(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "unguarded.py"
    script.write_text(
        "import asyncio\n"
        "from sim_harness.shared_estimates import SharedEstimates\n"
        "from sim_harness.estimate_pool import EstimatePool, EstimatePoolError\n"
        "async def main():\n"
        "    try:\n"
        "        await EstimatePool(SharedEstimates()).start()\n"
        "    except EstimatePoolError as exc:\n"
        "        print('refused:', exc)\n"
        "asyncio.run(main())\n"
    )
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, str(script)], cwd=root, capture_output=True, text=True, timeout=120,
        env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert "refused: the estimate workers did not start" in done.stdout, done.stdout + done.stderr
    assert 'if __name__ == "__main__":' in done.stdout
