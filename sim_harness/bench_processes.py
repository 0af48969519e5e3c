"""``uwb-swarm bench processes``: one ``uwb-swarm agent`` process per robot, on loopback, as robots run them.

N agents (``--sizes``, default 8) each run in a process of their own, for ``--frames`` frame periods
(default 600: 60 s at 10 Hz), in the ``nominal`` scenario (no fault: every exclusion is a false one) and in
``paper-like``, fed by one of two sources (``--source``, default both, alternating):

- ``sim``: each process has its own simulated radio (``uwb-swarm agent --source sim``: every process builds
  the same seeded world on the wall clock, from the same ``--t0``; the world loops, forwards then backwards);
- ``replay``: the scenario is simulated once here for the run's length (and a start-up slack) and written as
  a range log; every process plays it (``--source replay:FILE?at=T&own=1``: the log's first row at the same
  wall time ``T`` for all, each agent publishing the rows its node initiated), as a robot takes ranges from
  its radio: no process simulates the world. The agents are told the scenario's range noise (``--sigma``),
  which the sim source gives them itself.

Unlike ``bench swarm``, nothing is shared: each agent takes its frames from the reports that reached it,
when they reached it. :func:`run_agents` starts and measures the processes (``bench swarm`` uses it too).

Every :data:`SAMPLE_S` seconds the bench queries every agent's state over Zenoh and reports, per scenario:

- the share of agent samples in which the swarm's verdict (as that agent tallied it) excluded an honest node,
  and the share in which the agent's own ballot named one;
- the fault episodes agreed: those during which every agent's verdict named the faulty node at some sample;
- frames run and slots missed per agent, frame compute time (median and p99 over agents' medians and p99s),
  CPU per agent and of all of them (a share of one core, from ``/proc``), processor time per frame run, and
  resident memory.

Samples are labelled with the faults of the world the agents see: for ``sim``, those of the world every
agent's sim source builds (:func:`scenario_faults`), looped as it loops (:func:`fault_windows`); for
``replay``, the played log's own labels (:func:`label_windows`), on the log's time line.

The pure parts are :func:`scenario_faults`, :func:`fault_windows`, :func:`label_windows`,
:func:`sample_numbers` and :func:`format_rows`; the rest starts processes and queries.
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
    source: str = "sim"
    """Where the agents' ranges came from: ``sim`` (each process simulates the world) or ``replay`` (each
    plays one log simulated beforehand)."""
    cpu_total: float = float("nan")
    """CPU of all the agent processes together, in cores."""
    cpu_ms_per_frame: float = float("nan")
    """Processor time of an agent process per frame it ran, ms (median over agents): what a frame costs
    whole (taking in reports, estimating, voting), less sensitive to other work on the machine than the
    frame rate kept; at 10 Hz, N agents need ``N * cpu_ms_per_frame / 100`` cores."""
    rss_growth_mb_min: float = float("nan")
    """Growth of an agent process's resident memory over the measurement, MB a minute (median over agents):
    a process that keeps what it no longer needs grows steadily."""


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


@dataclass(frozen=True)
class AgentRun:
    """What :func:`run_agents` measured of agent processes over one run."""

    agents: tuple[str, ...]
    start: float
    """Wall time (Unix) at which the measurement began."""
    elapsed: float
    """Seconds measured."""
    samples: tuple[Sample, ...]
    frames: dict[str, int]
    """Frames run by each agent during the measurement."""
    missed: dict[str, int]
    """Frame slots each agent missed during the measurement."""
    frame_ms: dict[str, dict[str, float]]
    """Each agent's frame compute time statistics at the end (``median``, ``p99``, ... ms)."""
    counters: dict[str, dict[str, int]]
    """Each agent's counters' growth during the measurement."""
    cpu: dict[str, float]
    """Each process's CPU over the measurement, in cores."""
    rss_mb: dict[str, float]
    """Each process's resident memory at the end, MB."""
    rss_start_mb: dict[str, float]
    """Each process's resident memory when the measurement began, MB."""


def run_agents(
    n: int,
    duration_s: float,
    source_args: Sequence[str],
    world_time,
    measure_from: float | None = None,
    extra_args: Sequence[str] = (),
) -> AgentRun:
    """Start ``n`` ``uwb-swarm agent`` processes (ids ``1``..``n``) on loopback, each given ``source_args``
    (``--source ...`` and its options) and ``extra_args``, wait until every one sees every other, and
    measure them for ``duration_s`` seconds from then (not before wall time ``measure_from``): state samples
    every :data:`SAMPLE_S` (stamped ``world_time(wall time)``), counters, frame times, CPU and memory. The
    processes are stopped before it returns.

    Raises:
        RuntimeError: the agents did not all come up within :data:`START_TIMEOUT_S`.
    """
    prefix = f"bench/{uuid.uuid4().hex[:12]}/uwb"
    keys = SwarmKeys("procs", prefix)
    agents = tuple(str(k) for k in range(1, n + 1))
    session = open_session(build_config(ZenohOptions(adminspace=True)))
    procs: dict[str, subprocess.Popen] = {}
    samples: list[Sample] = []
    try:
        endpoint = next(loc for loc in bound_locators(session) if loc.startswith("tcp/"))
        for node in agents:
            command = [
                sys.executable, "-m", "agent.cli", "agent", "--id", node, "--swarm", "procs",
                "--prefix", prefix, "--connect", endpoint, *source_args, *extra_args,
            ]  # fmt: skip
            procs[node] = subprocess.Popen(
                command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            states = {s.node: s for s in query_states(session, keys, timeout_s=1.0).states}
            if set(states) == set(agents) and all(set(agents) <= set(s.members) for s in states.values()):
                break
            dead = [node for node, p in procs.items() if p.poll() is not None]
            if dead:
                raise RuntimeError(f"agent processes {dead} exited (code {procs[dead[0]].returncode})")
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {sorted(states)} of {n} agents came up")
            time.sleep(0.2)
        if measure_from is not None and time.time() < measure_from:
            time.sleep(measure_from - time.time())
            for _ in range(5):  # the counters the measurement starts from, of every agent
                states = {s.node: s for s in query_states(session, keys, timeout_s=1.0).states}
                if set(states) == set(agents):
                    break
        start = time.time()
        usage0 = {node: _cpu_and_rss(p.pid) for node, p in procs.items()}
        counters0 = {node: dict(s.counters) for node, s in states.items()}
        while time.time() - start < duration_s:
            for s in query_states(session, keys, timeout_s=1.0).states:
                own = tuple(sorted(s.ballots.get(s.node, ())))
                samples.append(Sample(world_time(time.time()), s.node, tuple(s.excluded), own))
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
    grown = {
        a: {k: v - counters0.get(a, {}).get(k, 0) for k, v in final[a].counters.items()} for a in final
    }
    return AgentRun(
        agents=agents,
        start=start,
        elapsed=elapsed,
        samples=tuple(samples),
        frames={a: c.get("frames", 0) for a, c in grown.items()},
        missed={a: c.get("frames.missed", 0) for a, c in grown.items()},
        frame_ms={a: dict(final[a].frame_ms) for a in final},
        counters=grown,
        cpu={a: (usage[a][0] - usage0[a][0]) / elapsed for a in agents},
        rss_mb={a: usage[a][1] for a in agents},
        rss_start_mb={a: usage0[a][1] for a in agents},
    )


def label_windows(
    labels: Sequence[tuple[float, frozenset[str]]], t_end: float
) -> list[tuple[float, float, str]]:
    """The ``(start, end, node)`` windows of a simulated run's label rows (``(t, faulty set)`` at the first
    round and wherever the set changes, :meth:`sim_harness.simulate.SimulationResult.label_rows`), the
    last ending at ``t_end``."""
    windows = []
    open_at: dict[str, float] = {}
    for t, nodes in [*labels, (t_end, frozenset())]:
        for node in sorted(set(open_at) - nodes):
            windows.append((open_at.pop(node), t, node))
        for node in nodes:
            open_at.setdefault(node, t)
    return sorted(windows)


SOURCES = ("sim", "replay")
"""How the agent processes get their ranges (``--source``)."""
REPLAY_LEAD_S = (2.0, 0.75)
"""The replayed log's first row plays ``a + b * N`` seconds after N agents are launched (they start
meanwhile: a few seconds each on a loaded 2-core machine, one after another)."""
REPLAY_SLACK_S = START_TIMEOUT_S + 2.0
"""Log seconds simulated beyond the lead and the measurement: the agents' start-up if it takes longer than
the lead (up to :data:`START_TIMEOUT_S`); the measurement then begins once they are all up."""


def replay_lead_s(n: int) -> float:
    """Seconds from the launch of ``n`` agent processes to the replayed log's first row."""
    a, b = REPLAY_LEAD_S
    return a + b * n


def simulated_replay_log(scenario_name: str, n: int, seconds: float, directory: Path):
    """Simulate ``scenario_name`` with ``n`` robots at :data:`SEED` for ``seconds`` and write its run
    directory; returns the result and the path of its ``ranges.csv``."""
    from sim_harness.simulate import simulate, write_run

    scenario = replace(get_scenario(scenario_name), n_nodes=n, duration_s=seconds)
    result = simulate(scenario, SEED)
    return result, write_run(result, directory).ranges


def run_one(scenario_name: str, n: int, frames: int, source: str = "sim") -> ProcessBenchRow:
    """Run ``n`` agent processes on ``scenario_name`` for ``frames`` frame periods and measure them.

    ``source`` ``sim``: every process simulates the world (``--source sim``, one ``--t0``); ``replay``: the
    scenario is simulated once here and written as a log, and every process plays it (``--source
    replay:FILE?at=T&own=1``, the same ``T`` for all, each agent publishing the rows its node initiated),
    so that no process simulates the world; samples are labelled from that log's own labels.
    """
    duration = frames / 10.0
    if source == "sim":
        faults, period = scenario_faults(scenario_name, n)
        t0 = time.time() + 5.0  # world time 0 a little after the agents start
        args = [
            "--source", "sim", "--scenario", scenario_name, "--seed", str(SEED), "--t0", f"{t0:.3f}",
            "--nodes", str(n),
        ]  # fmt: skip
        run = run_agents(n, duration, args, world_time=lambda t: t - t0)
        w_start = run.start - t0
        windows = fault_windows(faults, period, w_start, w_start + run.elapsed)
        return process_row(scenario_name, source, n, run, windows, w_start)
    if source != "replay":
        raise ValueError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
    run, windows, w_start = replay_run(scenario_name, n, frames)
    return process_row(scenario_name, source, n, run, windows, w_start)


def replay_run(
    scenario_name: str, n: int, frames: int, extra_args: Sequence[str] = ()
) -> tuple[AgentRun, list[tuple[float, float, str]], float]:
    """Simulate ``scenario_name`` with ``n`` robots once, write it as a log and run ``n`` agent processes
    playing it from one wall-clock origin for ``frames`` frame periods (:func:`run_agents`). Returns the
    run, the log's fault windows and the log time at which the measurement began (the samples' time line).

    Raises:
        RuntimeError: the agents did not come up, or came up so late that the log ended before the run.
    """
    import tempfile

    duration = frames / 10.0
    with tempfile.TemporaryDirectory(prefix="bench-processes-") as tmp:
        lead = replay_lead_s(n)
        seconds = lead + duration + REPLAY_SLACK_S
        result, log = simulated_replay_log(scenario_name, n, seconds, Path(tmp) / "run")
        t_first = result.measurements[0].t
        t_last = result.measurements[-1].t
        at = time.time() + lead
        args = ["--source", f"replay:{log}?at={at:.3f}&own=1", "--sigma", repr(result.sigma)]
        run = run_agents(
            n, duration, args, world_time=lambda t: t - at + t_first, measure_from=at + 1.0,
            extra_args=extra_args,
        )  # fmt: skip
    w_start = run.start - at + t_first
    if w_start + run.elapsed > t_last:
        raise RuntimeError(
            f"the agents came up {run.start - at:.0f} s after the log began playing: it ended before the run"
        )
    return run, label_windows(result.label_rows(), t_last), w_start


def run_numbers(run: AgentRun, windows, w_start: float) -> tuple[float, float, int, int]:
    """:func:`sample_numbers` of a run whose faults are ``windows`` (in the samples' world time) and whose
    measurement began at world time ``w_start``: episodes wholly inside the run, ending at least 2 s
    before its end."""
    w_end = w_start + run.elapsed

    def faulty_at(t: float) -> frozenset[str]:
        return frozenset(node for a, b, node in windows if a <= t < b)

    episodes = [w for w in windows if w[0] >= w_start and w[1] <= w_end - 2.0]
    return sample_numbers(run.samples, faulty_at, episodes, run.agents)


def process_row(scenario_name, source, n, run: AgentRun, windows, w_start: float) -> ProcessBenchRow:
    """The table row of one run; ``windows`` are the faults in the samples' world time, ``w_start`` the
    world time at which the measurement began."""
    verdict_pct, ballot_pct, n_faults, agreed = run_numbers(run, windows, w_start)
    ran, missed = list(run.frames.values()), list(run.missed.values())
    medians = [s.get("median", float("nan")) for s in run.frame_ms.values()]
    p99s = [s.get("p99", float("nan")) for s in run.frame_ms.values()]
    cpu = [run.cpu[a] for a in run.agents]
    return ProcessBenchRow(
        scenario=scenario_name,
        agents=n,
        seconds=run.elapsed,
        samples=len(run.samples),
        honest_verdict_pct=verdict_pct,
        honest_ballot_pct=ballot_pct,
        faults=n_faults,
        agreed=agreed,
        frames=statistics.median(ran) if ran else 0.0,
        missed_pct=100.0 * sum(missed) / max(1, sum(ran) + sum(missed)),
        frame_ms=statistics.median(medians) if medians else float("nan"),
        frame_p99_ms=max(p99s) if p99s else float("nan"),
        cpu_cores=statistics.median(cpu),
        rss_mb=statistics.median(run.rss_mb[a] for a in run.agents),
        source=source,
        cpu_total=sum(cpu),
        cpu_ms_per_frame=statistics.median(
            1e3 * run.cpu[a] * run.elapsed / max(run.frames.get(a, 0), 1) for a in run.agents
        ),
        rss_growth_mb_min=statistics.median(
            60.0 * (run.rss_mb[a] - run.rss_start_mb[a]) / max(run.elapsed, 1e-9)
            for a in run.agents
        ),
    )


def format_rows(rows: Sequence[ProcessBenchRow]) -> str:
    """The table ``bench processes`` prints."""
    head = (
        f"{'scenario':<11} {'source':<6} {'N':>3} {'s':>5} {'samples':>7} "
        f"{'honest excl. (verdict/ballot) %':>31} {'agreed':>7} {'frames':>7} {'missed %':>8} "
        f"{'frame ms (med/p99)':>18} {'cores/agent':>11} {'cores total':>11} {'CPU ms/frame':>12} "
        f"{'RSS MB':>7} {'MB/min':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.scenario:<11} {r.source:<6} {r.agents:>3} {r.seconds:>5.0f} {r.samples:>7} "
            f"{r.honest_verdict_pct:>15.2f} / {r.honest_ballot_pct:<13.2f} {r.agreed:>3}/{r.faults:<3} "
            f"{r.frames:>7.0f} {r.missed_pct:>8.2f} {r.frame_ms:>8.2f} / {r.frame_p99_ms:<7.1f} "
            f"{r.cpu_cores:>11.3f} {r.cpu_total:>11.3f} {r.cpu_ms_per_frame:>12.1f} {r.rss_mb:>7.0f} "
            f"{r.rss_growth_mb_min:>7.2f}"
        )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    from agent.agent_cli import cli_error

    sizes = tuple(int(x) for x in str(args.sizes).split(",") if x.strip())
    if sizes == (4, 8, 16, 32, 64):  # the shared default of --sizes: this bench's own is 8
        sizes = (8,)
    if any(n < 3 for n in sizes):
        raise cli_error(f"bench processes: every swarm needs at least 3 agents, got --sizes {args.sizes}")
    choice = getattr(args, "source", None) or "both"
    if choice not in (*SOURCES, "both"):
        raise cli_error(f"bench processes: --source is sim, replay or both, got {choice!r}")
    sources = SOURCES if choice == "both" else (choice,)
    # --frames defaults to the estimation bench's 30: this bench's own default is 600 (60 s at 10 Hz)
    frames = max(100, int(args.frames)) if int(args.frames) != 30 else 600
    rows = []
    for n in sizes:
        for name in SCENARIOS:
            for source in sources:
                print(
                    f"bench processes: {n} agent processes, {name}, source {source}, {frames / 10:.0f} s ...",
                    flush=True,
                )
                rows.append(run_one(name, n, frames, source))
    print(format_rows(rows))
    print(
        "source sim: every agent process simulates the world (--source sim); replay: the scenario simulated "
        "once beforehand and played by every process from one wall-clock origin (--source "
        "replay:FILE?at=T&own=1), so no process simulates the world; cores/agent: median CPU of one agent "
        "process; cores total: all of them together; CPU ms/frame: an agent process's processor time per "
        "frame it ran (median); RSS: median resident memory of one agent process at the end; MB/min: its "
        "growth over the measurement (median)"
    )
    return 0
