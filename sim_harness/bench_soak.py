"""``uwb-swarm bench soak``: a signed swarm of 8 agents for 30 minutes, watched for leaks and missed frames.

A benchmark script, not a test: the paper-like scenario (faults come and go, so agents exclude and re-admit
nodes all along) with ``--sizes`` agents (default 8) in this process at 10 Hz, at the agents' own frame
configuration (evidence over frames on), every message signed and
verified against a roster made for the run, the agents sharing one Zenoh session and their identical
frames (as ``bench swarm``'s ``shared`` rows), for ``--frames`` frame periods (default 18000: 30 minutes).

Every ``SAMPLE_S`` seconds it samples the process: resident memory (``VmRSS``), asyncio tasks, open file
descriptors, threads, and the frame slots run and missed by all agents. After a warm-up of ``WARMUP_S``
it reports resident memory against its value at the end of the warm-up (growth and the largest excursion),
the spread of tasks, descriptors and threads, and the share of frame slots missed over the whole run.
The simulated world's motion for the whole run is integrated before it starts (otherwise the world's
trajectory grows by about 2.5 kB a second from the 10th minute on, which is the simulator's, not the
agents'); the swarm's list of decisions (a few hundred bytes per exclusion) is kept as in any run.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import os
import statistics
import threading
import time
import uuid
from dataclasses import dataclass, replace

from agent.cli import default_frame_config
from protocol.signing import Roster, RosterEntry, SigningKey
from sim_harness.scenarios import get_scenario
from sim_harness.swarm import Swarm, swarm_agent_config

SAMPLE_S = 10.0
"""Seconds between samples."""
WARMUP_S = 120.0
"""Samples before this (seconds after the start) are the warm-up: memory is compared with its end."""
DEFAULT_FRAMES = 18_000
"""Frame periods of a soak unless ``--frames`` asks for more than the bench default: 30 min at 10 Hz."""


@dataclass(frozen=True)
class SoakSample:
    """The process at one moment of the soak."""

    t_s: float
    """Seconds since the world started."""
    rss_mb: float
    """Resident memory, MiB."""
    tasks: int
    """asyncio tasks alive."""
    fds: int
    """Open file descriptors."""
    threads: int
    """Threads of the process (Python's and Zenoh's)."""
    frames: int
    """Frame slots run by all agents so far."""
    missed: int
    """Frame slots missed by all agents so far."""


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def sample(swarm, t0: float) -> SoakSample:
    """The process now (see :class:`SoakSample`)."""
    counters = swarm.agent_counters().values()
    return SoakSample(
        t_s=time.monotonic() - t0,
        rss_mb=_rss_mb(),
        tasks=len(asyncio.all_tasks()),
        fds=len(os.listdir("/proc/self/fd")),
        threads=_threads(),
        frames=sum(c.get("frames", 0) for c in counters),
        missed=sum(c.get("frames.missed", 0) for c in counters),
    )


async def soak(n: int, frames: int, seed: int = 0, on_sample=None) -> tuple[list[SoakSample], dict[str, int]]:
    """Run the soak; returns the samples and the summed agent counters at the end."""
    rate = 10.0
    scenario = replace(
        get_scenario("paper-like"), name=f"soak-{n}", n_nodes=n, duration_s=frames / rate, round_rate_hz=rate
    )
    ids = tuple(str(i) for i in range(1, n + 1))
    keys = {
        node: SigningKey.from_seed(hashlib.sha256(f"soak/{seed}/{node}".encode()).digest()) for node in ids
    }
    roster = Roster.of(RosterEntry(node, (key.public_raw,)) for node, key in keys.items())
    # the agents' own frame configuration (evidence over frames on): the detector's state is what a long
    # run accumulates
    config = swarm_agent_config(frame=replace(default_frame_config(), period_s=1.0 / rate))
    samples: list[SoakSample] = []
    async with Swarm(
        scenario,
        seed,
        prefix=f"soak/{uuid.uuid4().hex[:12]}/uwb",
        config=config,
        record=False,
        share_session=True,
        roster=roster,
        signing_keys=keys,
        mesh_timeout_s=30.0,
    ) as swarm:
        # The simulated world integrates its robots' motion in chunks as the run reaches them (the swarm
        # integrates the first 10 minutes before it starts): integrate all of it now, so that its growing
        # trajectory is not counted as the agents' memory.
        swarm.built.world.positions(float(scenario.duration_s) + 1.0)
        t0 = time.monotonic()

        def on_tick(s) -> None:
            samples.append(sample(s, t0))
            if on_sample is not None:
                on_sample(samples[-1])

        await swarm.run(on_tick=on_tick, tick_s=SAMPLE_S)
        totals: dict[str, int] = {}
        for c in swarm.agent_counters().values():
            for k, v in c.items():
                totals[k] = totals.get(k, 0) + v
    return samples, totals


def summary(samples: list[SoakSample], totals: dict[str, int]) -> list[str]:
    """The soak's figures, one line each."""
    warm = [s for s in samples if s.t_s >= WARMUP_S] or samples
    base = warm[0].rss_mb
    rss = [s.rss_mb for s in warm]
    last = samples[-1]
    slots = last.frames + last.missed
    rejected = sum(v for k, v in totals.items() if k.startswith("invalid."))
    return [
        f"duration {last.t_s / 60:.1f} min, {len(samples)} samples every {SAMPLE_S:g} s",
        f"resident memory after warm-up ({WARMUP_S:g} s): {base:.1f} MiB; at the end {rss[-1]:.1f} MiB "
        f"({100 * (rss[-1] - base) / base:+.1f} %); range {min(rss):.1f}-{max(rss):.1f} MiB "
        f"({100 * (max(rss) - base) / base:+.1f} % at most); median {statistics.median(rss):.1f} MiB",
        f"asyncio tasks {min(s.tasks for s in warm)}-{max(s.tasks for s in warm)}, file descriptors "
        f"{min(s.fds for s in warm)}-{max(s.fds for s in warm)}, threads "
        f"{min(s.threads for s in warm)}-{max(s.threads for s in warm)} (after warm-up)",
        f"frame slots {slots}, missed {last.missed} ({100 * last.missed / max(slots, 1):.2f} %)",
        f"messages verified {totals.get('rx.verified', 0)}, rejected {rejected}; "
        f"exclusions {totals.get('verdict.excluded', 0)}, "
        f"re-admissions {totals.get('verdict.readmitted', 0)}",
    ]


def main(args: argparse.Namespace) -> int:
    """Run the soak and print its samples and figures."""
    raw = getattr(args, "sizes", None)
    n = 8 if not raw or "," in str(raw) else int(raw)
    frames = int(getattr(args, "frames", 0))
    frames = frames if frames > 300 else DEFAULT_FRAMES
    print(
        f"soak: {n} signed agents in one process, paper-like scenario, 10 Hz, {frames / 600:.1f} min; "
        f"a sample every {SAMPLE_S:g} s"
    )
    print(f"{'t s':>7} {'RSS MiB':>8} {'tasks':>5} {'fds':>4} {'threads':>7} {'frames':>8} {'missed':>6}")

    def show(s: SoakSample) -> None:
        print(
            f"{s.t_s:>7.0f} {s.rss_mb:>8.1f} {s.tasks:>5} {s.fds:>4} {s.threads:>7} "
            f"{s.frames:>8} {s.missed:>6}",
            flush=True,
        )

    samples, totals = asyncio.run(soak(n, frames, on_sample=show))
    print()
    for line in summary(samples, totals):
        print(line)
    return 0
