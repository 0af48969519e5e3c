"""``uwb-swarm bench processes``: one ``uwb-swarm agent`` process per robot, on loopback, as robots run them.

N agents (``--sizes``, default 8) each run in a process of their own with their own simulated radio (the
``sim`` source of ``uwb-swarm agent``: every process builds the same seeded world on the wall clock, from the
same ``--t0``; the world loops, forwards then backwards), for ``--frames`` frame periods (default 600: 60 s at
10 Hz), in the ``nominal`` scenario (no fault: every exclusion is a false one) and in ``paper-like``. Unlike
``bench swarm``, nothing is shared: each agent takes its frames from the reports that reached it, when they
reached it.

Every :data:`SAMPLE_S` seconds the bench queries every agent's state over Zenoh and reports, per scenario:

Samples are labelled with the faults of the world the agents simulate (:func:`scenario_faults`), looped as
it loops (:func:`fault_windows`).

- the share of agent samples in which the swarm's verdict (as that agent tallied it) excluded an honest node,
  and the share in which the agent's own ballot named one;
- the fault episodes agreed: those during which every agent's verdict named the faulty node at some sample;
- frames run and slots missed per agent, frame compute time (median and p99 over agents' medians and p99s),
  CPU per agent (a share of one core, from ``/proc``) and resident memory.

The pure parts are :func:`scenario_faults`, :func:`fault_windows`, :func:`sample_numbers` and
:func:`format_rows`; the rest starts processes and queries.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from agent.query import query_states
from agent.zenoh_config import ZenohOptions, bound_locators, build_config, close_session, open_session
from firmware.faults import ReplyTimingFault
from protocol.keys import SwarmKeys
from sim_harness.scenarios import build, get_scenario

SAMPLE_S = 0.2
"""Seconds between state samples."""
START_TIMEOUT_S = 60.0
"""Longest wait for every agent to see every other one and run frames."""
SCENARIOS = ("nominal", "paper-like")
"""The scenarios measured."""
SEED = 0
"""The scenarios' seed."""
ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Sample:
    """One agent's state at one moment."""

    t: float
    """World time of the sample, seconds."""
    node: str
    verdict: tuple[str, ...]
    """The swarm's excluded nodes, as this agent tallied them."""
    ballot: tuple[str, ...]
    """The nodes this agent's own ballot names."""


@dataclass(frozen=True)
class ProcessBenchRow:
    """One scenario's run."""

    scenario: str
    agents: int
    seconds: float
    samples: int
    honest_verdict_pct: float
    """Agent samples whose swarm verdict excluded an honest node, %."""
    honest_ballot_pct: float
    """Agent samples whose own ballot named an honest node, %."""
    faults: int
    """Fault episodes of the run (ending at least 2 s before its end)."""
    agreed: int
    """Of those, the episodes in which every agent's verdict named the faulty node at some sample."""
    frames: float
    """Frames run per agent (median)."""
    missed_pct: float
    """Frame slots missed, % of all slots (all agents)."""
    frame_ms: float
    """Median over agents of their median frame compute time, ms."""
    frame_p99_ms: float
    """Largest of the agents' p99 frame compute times, ms."""
    cpu_cores: float
    """CPU per agent process, in cores (median)."""
    rss_mb: float
    """Resident memory per agent process, MB (median)."""


def sample_numbers(
    samples: Sequence[Sample], faulty_at, episodes: Sequence[tuple[float, float, str]], agents: Sequence[str]
) -> tuple[float, float, int, int]:
    """``(honest verdict %, honest ballot %, fault episodes, agreed episodes)`` from state samples;
    ``faulty_at(t)`` gives the faulty set at world time ``t``, ``episodes`` the ``(start, end, node)``
    windows of the faults."""
    if not samples:
        return 0.0, 0.0, len(episodes), 0
    verdict = sum(bool(set(s.verdict) - faulty_at(s.t)) for s in samples)
    ballot = sum(bool(set(s.ballot) - faulty_at(s.t)) for s in samples)
    agreed = 0
    for start, end, node in episodes:
        named = {s.node for s in samples if start <= s.t < end and node in s.verdict}
        agreed += set(agents) <= named
    return 100.0 * verdict / len(samples), 100.0 * ballot / len(samples), len(episodes), agreed


def scenario_faults(scenario_name: str, n: int) -> tuple[list[tuple[float, float, str]], float]:
    """The node faults ``(start, end, node)`` of the world every agent's sim source builds for
    ``scenario_name`` with ``n`` nodes at :data:`SEED`, and that world's length."""
    scenario = replace(get_scenario(scenario_name), n_nodes=n)
    built = build(scenario, SEED)
    faults = [(f.start_s, f.end_s, f.node) for f in built.faults if isinstance(f, ReplyTimingFault)]
    return faults, float(scenario.duration_s)


def fault_windows(
    faults: Sequence[tuple[float, float, str]], duration_s: float, t_from: float, t_to: float
) -> list[tuple[float, float, str]]:
    """The ``(start, end, node)`` windows of ``faults`` over times ``[t_from, t_to)`` since world time 0 of a
    scenario of ``duration_s`` seconds looped as the agents' sim source loops it
    (:func:`sim_harness.sim_source.looped_time`: forwards, backwards, forwards ...); each window is clipped
    to its pass."""
    windows = []
    for k in range(math.floor(t_from / duration_s), math.floor(t_to / duration_s) + 1):
        base = k * duration_s
        for start, end, node in faults:
            a, b = max(0.0, start), min(duration_s, end)
            if k % 2:  # a backward pass: world time duration - (t - base)
                a, b = duration_s - b, duration_s - a
            a, b = base + a, base + b
            if a < b and b > t_from and a < t_to:
                windows.append((a, b, node))
    return sorted(windows)


def _cpu_and_rss(pid: int) -> tuple[float, float]:
    """Processor seconds used so far and resident memory (MB) of a process, from ``/proc``."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks = os.sysconf("SC_CLK_TCK")
        cpu = (int(fields[11]) + int(fields[12])) / ticks
        rss = 0.0
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
        return cpu, rss
    except (OSError, IndexError, ValueError):
        return float("nan"), float("nan")


def run_one(scenario_name: str, n: int, frames: int) -> ProcessBenchRow:
    """Run ``n`` agent processes on ``scenario_name`` for ``frames`` frame periods and measure them."""
    faults, period = scenario_faults(scenario_name, n)
    duration = frames / 10.0
    prefix = f"bench/{uuid.uuid4().hex[:12]}/uwb"
    keys = SwarmKeys("procs", prefix)
    agents = tuple(str(k) for k in range(1, n + 1))
    session = open_session(build_config(ZenohOptions(adminspace=True)))
    procs: dict[str, subprocess.Popen] = {}
    samples: list[Sample] = []
    try:
        endpoint = next(loc for loc in bound_locators(session) if loc.startswith("tcp/"))
        t0 = time.time() + 5.0  # world time 0 a little after the agents start
        for node in agents:
            command = [
                sys.executable, "-m", "agent.cli", "agent", "--id", node, "--swarm", "procs",
                "--prefix", prefix, "--connect", endpoint, "--source", "sim", "--scenario", scenario_name,
                "--seed", str(SEED), "--t0", f"{t0:.3f}", "--nodes", str(n),
            ]  # fmt: skip
            procs[node] = subprocess.Popen(
                command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            states = {s.node: s for s in query_states(session, keys, timeout_s=1.0).states}
            if set(states) == set(agents) and all(set(agents) <= set(s.members) for s in states.values()):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {sorted(states)} of {n} agents came up")
            time.sleep(0.2)
        start = time.time()
        cpu0 = {node: _cpu_and_rss(p.pid)[0] for node, p in procs.items()}
        counters0 = {node: dict(s.counters) for node, s in states.items()}
        while time.time() - start < duration:
            for s in query_states(session, keys, timeout_s=1.0).states:
                own = tuple(sorted(s.ballots.get(s.node, ())))
                samples.append(Sample(time.time() - t0, s.node, tuple(s.excluded), own))
            time.sleep(SAMPLE_S)
        elapsed = time.time() - start
        final = {s.node: s for s in query_states(session, keys, timeout_s=1.0).states}
        usage = {node: _cpu_and_rss(p.pid) for node, p in procs.items()}
    finally:
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        close_session(session)
    windows = fault_windows(faults, period, start - t0, elapsed + (start - t0))

    def faulty_at(t: float) -> frozenset[str]:
        return frozenset(node for a, b, node in windows if a <= t < b)

    episodes = [w for w in windows if w[0] >= start - t0 and w[1] <= elapsed + (start - t0) - 2.0]
    verdict_pct, ballot_pct, n_faults, agreed = sample_numbers(samples, faulty_at, episodes, agents)
    ran = [final[a].counters.get("frames", 0) - counters0[a].get("frames", 0) for a in final]
    missed = [final[a].counters.get("frames.missed", 0) - counters0[a].get("frames.missed", 0) for a in final]
    medians = [final[a].frame_ms.get("median", float("nan")) for a in final]
    p99s = [final[a].frame_ms.get("p99", float("nan")) for a in final]
    cpu = [(usage[a][0] - cpu0[a]) / elapsed for a in agents]
    return ProcessBenchRow(
        scenario=scenario_name,
        agents=n,
        seconds=elapsed,
        samples=len(samples),
        honest_verdict_pct=verdict_pct,
        honest_ballot_pct=ballot_pct,
        faults=n_faults,
        agreed=agreed,
        frames=statistics.median(ran) if ran else 0.0,
        missed_pct=100.0 * sum(missed) / max(1, sum(ran) + sum(missed)),
        frame_ms=statistics.median(medians) if medians else float("nan"),
        frame_p99_ms=max(p99s) if p99s else float("nan"),
        cpu_cores=statistics.median(cpu),
        rss_mb=statistics.median(usage[a][1] for a in agents),
    )


def format_rows(rows: Sequence[ProcessBenchRow]) -> str:
    """The table ``bench processes`` prints."""
    head = (
        f"{'scenario':<11} {'N':>3} {'s':>5} {'samples':>7} {'honest excl. (verdict/ballot) %':>31} "
        f"{'agreed':>7} {'frames':>7} {'missed %':>8} {'frame ms (med/p99)':>18} {'cores/agent':>11} "
        f"{'RSS MB':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.scenario:<11} {r.agents:>3} {r.seconds:>5.0f} {r.samples:>7} "
            f"{r.honest_verdict_pct:>15.2f} / {r.honest_ballot_pct:<13.2f} {r.agreed:>3}/{r.faults:<3} "
            f"{r.frames:>7.0f} {r.missed_pct:>8.2f} {r.frame_ms:>8.2f} / {r.frame_p99_ms:<7.1f} "
            f"{r.cpu_cores:>11.3f} {r.rss_mb:>7.0f}"
        )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    sizes = tuple(int(x) for x in str(args.sizes).split(",") if x.strip())
    if sizes == (4, 8, 16, 32, 64):  # the shared default of --sizes: this bench's own is 8
        sizes = (8,)
    # --frames defaults to the estimation bench's 30: this bench's own default is 600 (60 s at 10 Hz)
    frames = max(100, int(args.frames)) if int(args.frames) != 30 else 600
    rows = []
    for n in sizes:
        for name in SCENARIOS:
            print(f"bench processes: {n} agent processes, {name}, {frames / 10:.0f} s ...", flush=True)
            rows.append(run_one(name, n, frames))
    print(format_rows(rows))
    return 0
