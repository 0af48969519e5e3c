"""``uwb-swarm bench swarm``: N agents in one process at 10 Hz, over Zenoh on loopback.

For N = 8, 16, 32 (``--sizes``) the paper-like scenario (grown to N robots) runs for ``--frames / 10``
seconds (at least 10) twice: with every agent computing every frame itself (``own``: what each robot
spends on its own CPU; in one process all N share this machine, so large N cannot keep up), and with
identical frames computed once and shared (``shared``: :class:`agent.core.SharedEstimates`). Reported per
run: per-agent frame compute time (median and p99 over all agents' frames), frames missed, CPU use
(process time / wall time, and per core), frames from a fault's onset to swarm-wide exclusion (median over
the onsets the swarm agreed on, and how many it agreed on), and messages and bytes per second sent and
received per agent.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import uuid
from dataclasses import dataclass, replace

import numpy as np

ESTIMATION_DEFAULT_SIZES = "4,8,16,32,64"
"""The bench parser's shared ``--sizes`` default (the estimation benchmark's); swarm sizes then default to
:data:`SWARM_SIZES`."""
SWARM_SIZES = (8, 16, 32)


@dataclass(frozen=True)
class SwarmBenchRow:
    """One benchmark run."""

    n: int
    """Agents (and robots)."""
    mode: str
    """``own`` (every agent computes every frame) or ``shared`` (identical frames computed once)."""
    duration_s: float
    """Wall time of the run."""
    frame_median_ms: float
    """Median per-agent frame compute time."""
    frame_p99_ms: float
    """99th percentile per-agent frame compute time."""
    missed_pct: float
    """Frame slots missed, percent of all slots."""
    cpu_cores: float
    """Process CPU time over wall time (cores busy)."""
    cpu_pct: float
    """``cpu_cores`` as a percentage of the machine's cores."""
    onsets: int
    """Fault onsets in the run."""
    agreed: int
    """Onsets on which every honest agent excluded the faulty node during the fault."""
    latency_frames: float | None
    """Median frames from onset to swarm-wide exclusion, over the agreed onsets."""
    latency_s: float | None
    """Median seconds from onset to swarm-wide exclusion."""
    tx_msgs: float
    """Messages published per second per agent."""
    tx_bytes: float
    """Bytes published per second per agent."""
    rx_msgs: float
    """Messages received per second per agent."""


def _sizes(args: argparse.Namespace) -> tuple[int, ...]:
    raw = getattr(args, "sizes", None)
    if not raw or raw == ESTIMATION_DEFAULT_SIZES:
        return SWARM_SIZES
    return tuple(int(x) for x in str(raw).split(",") if x.strip())


async def run_one(n: int, mode: str, duration_s: float, seed: int = 0) -> SwarmBenchRow:
    """Run the paper-like scenario with ``n`` agents for ``duration_s`` seconds and measure it."""
    from agent.core import AgentConfig
    from agent.estimation import EstimatorConfig
    from agent.swarm import Swarm
    from agent.tracker import FrameConfig
    from sim_harness.scenarios import get_scenario

    scenario = replace(get_scenario("paper-like"), name=f"paper-like-{n}", n_nodes=n, duration_s=duration_s)
    config = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=scenario.sigma)))
    prefix = f"bench/{uuid.uuid4().hex[:12]}/uwb"
    async with Swarm(
        scenario,
        seed,
        prefix=prefix,
        config=config,
        record=False,
        share_estimates=(mode == "shared"),
        mesh_timeout_s=30.0,
    ) as swarm:
        await swarm.run()
        times = np.concatenate([np.asarray(a.core.frame_times_ms()) for a in swarm.agents.values()])
        counters = [a.core.counters for a in swarm.agents.values()]
        outcomes = swarm.outcomes()
        wall, cpu = swarm.wall_s, swarm.cpu_s
    frames = sum(c.get("frames", 0) for c in counters)
    missed = sum(c.get("frames.missed", 0) for c in counters)
    agreed = [o for o in outcomes if o.latency_frames is not None]
    per_agent = max(len(counters), 1) * max(wall, 1e-9)
    tx = sum(c.get("tx.ranges", 0) + c.get("tx.ballots", 0) for c in counters)
    rx = sum(c.get("rx.ranges", 0) + c.get("rx.ballots", 0) + c.get("rx.self", 0) for c in counters)
    return SwarmBenchRow(
        n=n,
        mode=mode,
        duration_s=wall,
        frame_median_ms=float(np.median(times)) if times.size else 0.0,
        frame_p99_ms=float(np.percentile(times, 99)) if times.size else 0.0,
        missed_pct=100.0 * missed / max(frames + missed, 1),
        cpu_cores=cpu / max(wall, 1e-9),
        cpu_pct=100.0 * cpu / max(wall, 1e-9) / (os.cpu_count() or 1),
        onsets=len(outcomes),
        agreed=len(agreed),
        latency_frames=statistics.median(o.latency_frames for o in agreed) if agreed else None,
        latency_s=statistics.median(o.latency_s for o in agreed) if agreed else None,
        tx_msgs=tx / per_agent,
        tx_bytes=sum(c.get("tx.bytes", 0) for c in counters) / per_agent,
        rx_msgs=rx / per_agent,
    )


def format_rows(rows: list[SwarmBenchRow]) -> str:
    """The benchmark table."""
    head = (
        f"{'N':>3} {'mode':>6} {'frame med ms':>12} {'p99 ms':>7} {'missed %':>8} {'cores':>5} {'cpu %':>5} "
        f"{'agreed':>7} {'lat frames':>10} {'lat s':>5} {'tx msg/s':>8} {'tx B/s':>7} {'rx msg/s':>8}"
    )
    lines = [head]
    for r in rows:
        lat_f = f"{r.latency_frames:g}" if r.latency_frames is not None else "-"
        lat_s = f"{r.latency_s:.2f}" if r.latency_s is not None else "-"
        lines.append(
            f"{r.n:>3} {r.mode:>6} {r.frame_median_ms:>12.2f} {r.frame_p99_ms:>7.1f} {r.missed_pct:>8.1f} "
            f"{r.cpu_cores:>5.2f} {r.cpu_pct:>5.0f} {f'{r.agreed}/{r.onsets}':>7} {lat_f:>10} {lat_s:>5} "
            f"{r.tx_msgs:>8.1f} {r.tx_bytes:>7.0f} {r.rx_msgs:>8.1f}"
        )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    sizes = _sizes(args)
    duration = max(10.0, float(getattr(args, "frames", 100)) / 10.0)

    async def run_all() -> list[SwarmBenchRow]:
        rows = []
        for n in sizes:
            for mode in ("own", "shared"):
                row = await run_one(n, mode, duration)
                print(format_rows([row]).splitlines()[1], flush=True)
                rows.append(row)
        return rows

    print(
        f"swarm benchmark: paper-like scenario, {duration:g} s per run, 10 Hz frames, {os.cpu_count()} cores"
    )
    print(format_rows([]), flush=True)
    rows = asyncio.run(run_all())
    print()
    print(format_rows(rows))
    return 0
