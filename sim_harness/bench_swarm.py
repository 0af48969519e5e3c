"""``uwb-swarm bench swarm``: N agents over Zenoh on loopback, in one process or in several.

For N = 8, 16, 32 (``--sizes``) the paper-like scenario (grown to N robots; one moving node at a time has a
reply-timing bias of 0.3-1.5 m, half of the time) runs for ``--frames`` frame periods (at least 300, for a
few fault onsets per run: 30 s at 10 Hz, 60 s at 5 Hz):

- ``shared``, ``sess`` proc, ``procs`` 1: every agent in this process (:class:`sim_harness.swarm.Swarm`),
  sharing one Zenoh session, identical frames computed once for all of them
  (:class:`sim_harness.shared_estimates.SharedEstimates`) and each payload decoded once
  (:class:`protocol.codec.DecodeMemo`): what one machine needs to simulate the swarm;
- ``own``, ``sess`` agent: every agent with its own session, computing every frame and decoding every
  message itself: the frame compute time is what each robot spends on its own CPU (on one machine all N
  share its cores, so large N cannot keep up);
- ``shared`` over two worker processes (:class:`sim_harness.swarm_processes.ProcessSwarm`; each builds the
  same world and feeds its own agents; traffic between them crosses loopback TCP);
- for up to 16 agents, ``shared`` in one process with every agent accumulating evidence over frames
  (``ev`` on; the demo's detector; otherwise each agent judges every frame alone);
- for 16 agents and more, ``shared`` in one process with the shared estimates computed in a worker process
  (``ew`` 1; :class:`sim_harness.estimate_pool.EstimatePool`) while the agents' event loop goes on;
- for 32 agents and more, ``shared`` at 5 Hz (frames and ranging rounds) in one and in two processes, and
  in one with an estimate worker;
- for 8 and 16 agents, agents one per process (``procs`` N, ``own``, ``ev`` on): N ``uwb-swarm agent``
  processes at their defaults, each playing the paper-like scenario simulated once beforehand as a range
  log from one wall-clock origin (the deployment shape: no process simulates the world;
  :func:`sim_harness.bench_processes.replay_run`), with a second table of their per-agent CPU, memory and
  frame-time median and p99 (:func:`run_processes`);
- for 8 and 16 agents, ``shared`` in one process with every message signed and verified (``sig`` on:
  :mod:`protocol.signing`, a roster made for the run; the signatures are checked once per process,
  :class:`protocol.signing.VerifyMemo`, and every agent signs its own messages and checks its replay state).

With ``--outputs ros2``, ``foxglove`` or ``ros2+foxglove`` it runs instead the one-process ``shared``
configurations (each frame alone, and with evidence over frames) without and with those outputs on,
alternating: every agent publishing its poses and diagnostics on rmw_zenoh keys, read by a Zenoh subscriber
of the benchmark's own; the reference agent serving its Foxglove view, read by a WebSocket client that
subscribes to every channel (column ``out``; ``out msg/s``: messages those consumers received per second).

Reported per run: per-agent frame compute time on the agents' event loop (median and p99 over all agents'
frames; an estimate computed by a worker is not in it), frames missed and the frame rate the agents kept,
the share of own measurements refused as stale (the world fell behind), CPU use (process time of every
process, the estimate workers' included, over wall time, and per core), frames from a fault's onset to
swarm-wide exclusion (how many onsets the swarm agreed on, the median over those, and the same for the
detectable onsets only: :data:`sim_harness.swarm.DETECTABLE_SIGMA`; onsets in the last :data:`ONSET_MARGIN_S`
of a run are left out), and messages and bytes per second sent and received per agent.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import statistics
import uuid
from dataclasses import dataclass, replace

import numpy as np

from agent.estimation import EstimatorConfig
from agent.estimation.temporal import EvidenceConfig
from agent.foxglove import FoxgloveAddress
from agent.ros2.sink import Ros2Options
from agent.tracker import FrameConfig
from agent.zenoh_config import ZenohOptions, bound_locators, build_config, close_session, open_session
from protocol.signing import Roster, RosterEntry, SigningKey
from sim_harness.scenarios import get_scenario
from sim_harness.swarm import Swarm, swarm_agent_config
from sim_harness.swarm_outputs import OutputSpec
from sim_harness.swarm_processes import ProcessSwarm

ESTIMATION_DEFAULT_SIZES = "4,8,16,32,64"
"""The bench parser's shared ``--sizes`` default (the estimation benchmark's); swarm sizes then default to
:data:`SWARM_SIZES`."""
SWARM_SIZES = (8, 16, 32)
PROCESSES = (1, 2)
"""Worker processes of each configuration (1: every agent in this process)."""
ONSET_MARGIN_S = 2.0
"""Onsets this close to the end of a run are left out of the latency figures (too little of the fault is
run to judge it)."""
POOL_MIN_N = 16
"""Swarms of this size and more are also run with their shared estimates computed in a worker process
(``ew`` 1: :class:`sim_harness.estimate_pool.EstimatePool`)."""
EVIDENCE_MAX_N = 16
"""Swarms up to this size are also run with every agent accumulating evidence over frames."""
MIN_FRAMES = 300
"""Frame periods per run at least (whatever ``--frames`` asks): a few fault onsets per run at any rate."""
SLOW_RATE_HZ = 5.0
"""The frame (and ranging round) rate also measured, with shared frames, for swarms of 32 and more."""


@dataclass(frozen=True)
class SwarmBenchRow:
    """One benchmark run."""

    n: int
    """Agents (and robots)."""
    mode: str
    """``own`` (every agent computes every frame) or ``shared`` (identical frames computed once)."""
    processes: int
    """Worker processes (1: every agent in this process)."""
    rate_hz: float
    """Configured frame rate (and ranging round rate)."""
    evidence: bool
    """Each agent accumulates evidence over frames (else it judges every frame alone)."""
    session: str
    """``agent`` (one Zenoh session per agent) or ``proc`` (the agents of a process share one)."""
    duration_s: float
    """Wall time of the run."""
    frame_median_ms: float
    """Median per-agent frame compute time."""
    frame_p99_ms: float
    """99th percentile per-agent frame compute time."""
    missed_pct: float
    """Frame slots missed, percent of all slots."""
    frame_hz: float
    """Frames run per second per agent (the configured rate less the missed slots)."""
    stale_pct: float
    """Own measurements an agent refused as too old, percent: the world (stepped on the agents' event loop)
    fell behind real time, and the frames had fewer ranges than the radio measured."""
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
    detectable: int
    """Onsets whose fault is detectable (:attr:`sim_harness.swarm.OnsetOutcome.detectable`)."""
    detectable_agreed: int
    """Detectable onsets the swarm agreed on."""
    detectable_latency_frames: float | None
    """Median frames from onset to swarm-wide exclusion, over the agreed detectable onsets."""
    tx_msgs: float
    """Messages published per second per agent."""
    tx_bytes: float
    """Bytes published per second per agent."""
    rx_msgs: float
    """Messages received per second per agent."""
    estimate_workers: int = 0
    """Worker processes computing the shared estimates (0: on the agents' event loop)."""
    signed: bool = False
    """Every message signed and verified against a roster (:mod:`protocol.signing`)."""
    outputs: str = "-"
    """Outputs on (``ros2``, ``foxglove``, ``ros2+foxglove``; ``-``: none)."""
    out_msgs: float = 0.0
    """Messages per second the outputs' consumers received."""


def _sizes(args: argparse.Namespace) -> tuple[int, ...]:
    raw = getattr(args, "sizes", None)
    if not raw or raw == ESTIMATION_DEFAULT_SIZES:
        return SWARM_SIZES
    return tuple(int(x) for x in str(raw).split(",") if x.strip())


async def run_one(
    n: int,
    mode: str,
    duration_s: float,
    seed: int = 0,
    processes: int = 1,
    rate_hz: float = 10.0,
    share_session: bool = False,
    evidence: bool = False,
    estimate_workers: int = 0,
    signed: bool = False,
    outputs: str | None = None,
) -> SwarmBenchRow:
    """Run the paper-like scenario with ``n`` agents for ``duration_s`` seconds, frames and ranging rounds at
    ``rate_hz``, each agent judging every frame alone or (``evidence``) accumulating evidence over frames,
    and measure it; with ``outputs`` (``ros2``, ``foxglove``, ``ros2+foxglove``) on, and read by consumers."""
    scenario = replace(
        get_scenario("paper-like"),
        name=f"paper-like-{n}",
        n_nodes=n,
        duration_s=duration_s,
        round_rate_hz=rate_hz,
    )
    frame = FrameConfig(
        period_s=1.0 / rate_hz,
        estimator=EstimatorConfig(sigma=scenario.sigma),
        evidence=EvidenceConfig() if evidence else None,
    )
    config = swarm_agent_config(frame=frame)
    prefix = f"bench/{uuid.uuid4().hex[:12]}/uwb"
    common = {
        "prefix": prefix,
        "config": config,
        "record": False,
        "share_estimates": mode == "shared",
        "share_session": share_session,
        "mesh_timeout_s": 30.0,
    }
    spec = output_spec(outputs, prefix)
    if processes > 1:
        if spec:
            raise ValueError("outputs are measured with every agent in one process")
        swarm = ProcessSwarm(scenario, seed, processes=processes, tick_s=None, **common)
    consumers = _Consumers(spec)
    try:
        if processes == 1:
            # the consumer's session is opened before the agents run: opening one holds the interpreter lock
            # for a few hundred milliseconds, which the agents would see as missed frames
            endpoint = await consumers.open()
            signing: dict = {}
            if signed:
                keys = {f"{i}": SigningKey.from_seed(bytes([i % 256]) * 32) for i in range(1, n + 1)}
                roster = Roster.of(RosterEntry(node, (key.public_raw,)) for node, key in keys.items())
                signing = {"roster": roster, "signing_keys": keys}
            swarm = Swarm(
                scenario,
                seed,
                estimate_workers=estimate_workers,
                outputs=spec,
                connect=endpoint,
                **signing,
                **common,
            )
        async with swarm:
            async with consumers.reading(swarm):
                await swarm.run()
            times_by_agent = swarm.agent_frame_times()
            counters = list(swarm.agent_counters().values())
            end = swarm.t_end if swarm.t_end is not None else float("inf")
            outcomes = [o for o in swarm.outcomes() if end - o.onset.t >= ONSET_MARGIN_S]
            wall, cpu = swarm.wall_s, swarm.cpu_s
    finally:
        await consumers.close()
    consumed = consumers.received
    times = np.concatenate([np.asarray(t, dtype=float) for t in times_by_agent.values()] or [np.zeros(0)])
    frames = sum(c.get("frames", 0) for c in counters)
    missed = sum(c.get("frames.missed", 0) for c in counters)
    agreed = [o for o in outcomes if o.latency_frames is not None]
    detectable = [o for o in outcomes if o.detectable]
    detectable_agreed = [o for o in detectable if o.latency_frames is not None]
    per_agent = max(len(counters), 1) * max(wall, 1e-9)
    tx = sum(c.get("tx.ranges", 0) + c.get("tx.ballots", 0) for c in counters)
    rx = sum(c.get("rx.ranges", 0) + c.get("rx.ballots", 0) + c.get("rx.self", 0) for c in counters)
    missed_share = missed / max(frames + missed, 1)
    own = sum(c.get("own.ranges", 0) for c in counters)
    stale = sum(c.get("own.rejected", 0) for c in counters)
    return SwarmBenchRow(
        n=n,
        mode=mode,
        processes=processes,
        rate_hz=rate_hz,
        evidence=evidence,
        session="proc" if share_session else "agent",
        duration_s=wall,
        frame_median_ms=float(np.median(times)) if times.size else 0.0,
        frame_p99_ms=float(np.percentile(times, 99)) if times.size else 0.0,
        missed_pct=100.0 * missed_share,
        frame_hz=(1.0 - missed_share) / config.period_s,
        stale_pct=100.0 * stale / max(own + stale, 1),
        cpu_cores=cpu / max(wall, 1e-9),
        cpu_pct=100.0 * cpu / max(wall, 1e-9) / (os.cpu_count() or 1),
        onsets=len(outcomes),
        agreed=len(agreed),
        latency_frames=statistics.median(o.latency_frames for o in agreed) if agreed else None,
        latency_s=statistics.median(o.latency_s for o in agreed) if agreed else None,
        detectable=len(detectable),
        detectable_agreed=len(detectable_agreed),
        detectable_latency_frames=(
            statistics.median(o.latency_frames for o in detectable_agreed) if detectable_agreed else None
        ),
        tx_msgs=tx / per_agent,
        tx_bytes=sum(c.get("tx.bytes", 0) for c in counters) / per_agent,
        rx_msgs=rx / per_agent,
        estimate_workers=estimate_workers,
        signed=signed,
        outputs=spec.describe() if spec else "-",
        out_msgs=consumed / max(wall, 1e-9),
    )


def output_spec(outputs: str | None, prefix: str = "/uwb"):
    """The :class:`sim_harness.swarm_outputs.OutputSpec` of ``--outputs`` (None for none): ROS 2 topics under
    a namespace of this run, and a Foxglove server on a free port."""
    if not outputs:
        return None
    names = set(outputs.split("+"))
    unknown = names - {"ros2", "foxglove"}
    if unknown:
        raise ValueError(f"outputs are ros2, foxglove or ros2+foxglove, got {outputs!r}")
    ros = Ros2Options(prefix="/" + prefix.replace("/", "_").strip("_")) if "ros2" in names else None
    return OutputSpec(ros2=ros, foxglove=FoxgloveAddress(port=0) if "foxglove" in names else None)


class _Consumers:
    """What reads a benchmarked swarm's outputs: a Zenoh session subscribed to its ROS 2 topics (the swarm
    connects to it) and a Foxglove WebSocket client subscribed to every channel (in a thread);
    :attr:`received` counts their messages. Both are set up before the swarm runs."""

    def __init__(self, spec) -> None:
        self.spec = spec
        self.received = 0
        self._session = None
        if spec:
            import websockets.sync.client  # noqa: F401 (imported now, not in the client's thread)

    async def open(self) -> str | None:
        """Open the ROS 2 consumer's session (listening on loopback); returns its endpoint (None: no ROS 2
        output)."""
        if not self.spec or self.spec.ros2 is None:
            return None
        ros = self.spec.ros2

        def subscribe():
            session = open_session(build_config(ZenohOptions(adminspace=True)))
            session.declare_subscriber(f"{ros.domain}/{ros.prefix.strip('/')}/**", self._count)
            return session

        self._session = await asyncio.to_thread(subscribe)
        locators = await asyncio.to_thread(bound_locators, self._session)
        return next(loc for loc in locators if loc.startswith("tcp/"))

    async def close(self) -> None:
        session, self._session = self._session, None
        if session is not None:
            await asyncio.to_thread(close_session, session)

    @contextlib.asynccontextmanager
    async def reading(self, swarm):
        """Read the Foxglove view of ``swarm`` while the block runs."""
        import threading

        thread, stop = None, threading.Event()
        try:
            if self.spec and self.spec.foxglove is not None:
                (sink,) = [s for s in swarm.outputs.sinks[swarm.reference] if hasattr(s, "url")]
                thread = threading.Thread(target=self._watch, args=(sink.url, stop), daemon=True)
                thread.start()
            if self.spec:
                await asyncio.sleep(1.0)  # the consumers' set-up settles before the run
            yield self
        finally:
            stop.set()
            if thread is not None:
                await asyncio.to_thread(thread.join, 5.0)

    def _count(self, _sample) -> None:
        self.received += 1

    def _watch(self, url: str, stop) -> None:
        import json

        from websockets.sync.client import connect

        with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            next_id = 1
            while not stop.is_set():
                try:
                    msg = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes):
                    self.received += 1
                    continue
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    subs = [{"id": next_id + k, "channelId": c["id"]} for k, c in enumerate(op["channels"])]
                    next_id += len(subs)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def format_rows(rows: list[SwarmBenchRow], outputs: bool | None = None) -> str:
    """The benchmark table (with the ``out`` columns when ``outputs``, by default when a row has outputs)."""
    outputs = any(r.outputs != "-" for r in rows) if outputs is None else outputs
    head = (
        f"{'N':>3} {'mode':>6} {'ev':>3} {'procs':>5} {'sess':>5} {'ew':>2} {'sig':>3} {'rate':>4} "
        f"{'frame med ms':>12} "
        f"{'p99 ms':>7} {'missed %':>8} {'Hz':>5} {'stale %':>7} {'cores':>5} {'cpu %':>5} {'agreed':>7} "
        f"{'lat frames':>10} {'lat s':>5} {'det agreed':>10} {'det frames':>10} "
        f"{'tx msg/s':>8} {'tx B/s':>7} {'rx msg/s':>8}"
        + (f" {'out':>13} {'out msg/s':>9}" if outputs else "")
    )
    lines = [head]
    for r in rows:
        lat_f = f"{r.latency_frames:g}" if r.latency_frames is not None else "-"
        lat_s = f"{r.latency_s:.2f}" if r.latency_s is not None else "-"
        det_f = f"{r.detectable_latency_frames:g}" if r.detectable_latency_frames is not None else "-"
        lines.append(
            f"{r.n:>3} {r.mode:>6} {'on' if r.evidence else 'off':>3} {r.processes:>5} {r.session:>5} "
            f"{r.estimate_workers:>2} {'on' if r.signed else 'off':>3} "
            f"{r.rate_hz:>4g} "
            f"{r.frame_median_ms:>12.2f} {r.frame_p99_ms:>7.1f} {r.missed_pct:>8.1f} {r.frame_hz:>5.2f} "
            f"{r.stale_pct:>7.1f} {r.cpu_cores:>5.2f} {r.cpu_pct:>5.0f} {f'{r.agreed}/{r.onsets}':>7} "
            f"{lat_f:>10} {lat_s:>5} {f'{r.detectable_agreed}/{r.detectable}':>10} {det_f:>10} "
            f"{r.tx_msgs:>8.1f} {r.tx_bytes:>7.0f} {r.rx_msgs:>8.1f}"
            + (f" {r.outputs:>13} {r.out_msgs:>9.0f}" if outputs else "")
        )
    return "\n".join(lines)


def configurations(sizes: tuple[int, ...]) -> list[tuple[int, str, int, float, bool, bool, int]]:
    """``(n, mode, processes, rate_hz, share_session, evidence, estimate_workers)`` of every run (see the
    module docstring)."""
    runs = [(n, "shared", p, 10.0, True, False, 0) for n in sizes for p in PROCESSES]
    runs += [(n, "shared", 1, 10.0, True, False, 1) for n in sizes if n >= POOL_MIN_N]
    runs += [(n, "shared", 1, 10.0, True, True, 0) for n in sizes if n <= EVIDENCE_MAX_N]
    runs += [(n, "own", 1, 10.0, False, False, 0) for n in sizes]
    runs += [(n, "shared", p, SLOW_RATE_HZ, True, False, 0) for n in sizes if n >= 32 for p in PROCESSES]
    runs += [(n, "shared", 1, SLOW_RATE_HZ, True, False, 1) for n in sizes if n >= 32]
    return sorted(runs, key=lambda r: (r[0], r[1] == "own", -r[3], r[5], r[2], r[6]))


PROCESS_SIZES = (8, 16)
"""Swarm sizes also run as agents one per process (the deployment shape)."""


def process_configurations(sizes: tuple[int, ...]) -> list[int]:
    """The sizes run as ``uwb-swarm agent`` processes, one per robot, fed by a replayed log."""
    return [n for n in sizes if n in PROCESS_SIZES]


def run_processes(n: int, frames: int):
    """``n`` ``uwb-swarm agent`` processes playing one simulated paper-like log for ``frames`` frame periods
    (:func:`sim_harness.bench_processes.replay_run`, the launcher ``bench processes`` uses): the row of this
    table and the per-agent row of ``bench processes``' table.

    The table row's frame times are the median of the agents' medians and the largest of their p99s (an
    agent answers with its statistics, not every frame); its agreement counts the fault episodes every
    agent's verdict named at some state sample (0.2 s apart); it has no latency or detectability figures."""
    from sim_harness import bench_processes

    run, windows, w_start = bench_processes.replay_run("paper-like", n, frames)
    proc = bench_processes.process_row("paper-like", "replay", n, run, windows, w_start)
    _, _, onsets, agreed = bench_processes.run_numbers(run, windows, w_start)
    counters = list(run.counters.values())
    wall = max(run.elapsed, 1e-9)
    per_agent = max(len(counters), 1) * wall
    own = sum(c.get("own.ranges", 0) for c in counters)
    stale = sum(c.get("own.rejected", 0) for c in counters)
    tx = sum(c.get("tx.ranges", 0) + c.get("tx.ballots", 0) for c in counters)
    rx = sum(c.get("rx.ranges", 0) + c.get("rx.ballots", 0) + c.get("rx.self", 0) for c in counters)
    missed_share = proc.missed_pct / 100.0
    row = SwarmBenchRow(
        n=n,
        mode="own",
        processes=n,
        rate_hz=10.0,
        evidence=True,
        session="agent",
        duration_s=run.elapsed,
        frame_median_ms=proc.frame_ms,
        frame_p99_ms=proc.frame_p99_ms,
        missed_pct=proc.missed_pct,
        frame_hz=(1.0 - missed_share) * 10.0,
        stale_pct=100.0 * stale / max(own + stale, 1),
        cpu_cores=proc.cpu_total,
        cpu_pct=100.0 * proc.cpu_total / (os.cpu_count() or 1),
        onsets=onsets,
        agreed=agreed,
        latency_frames=None,
        latency_s=None,
        detectable=0,
        detectable_agreed=0,
        detectable_latency_frames=None,
        tx_msgs=tx / per_agent,
        tx_bytes=sum(c.get("tx.bytes", 0) for c in counters) / per_agent,
        rx_msgs=rx / per_agent,
    )
    return row, proc


SIGNED_SIZES = (8, 16)
"""Swarm sizes also run with every message signed and verified."""


def signed_configurations(sizes: tuple[int, ...]) -> list[tuple[int, str, int, float, bool, bool, int]]:
    """The runs repeated with signatures on: ``shared`` in one process at 10 Hz for 8 and 16 agents."""
    return [(n, "shared", 1, 10.0, True, False, 0) for n in sizes if n in SIGNED_SIZES]


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    sizes = _sizes(args)
    frames = max(MIN_FRAMES, int(getattr(args, "frames", MIN_FRAMES)))
    outputs = getattr(args, "outputs", None)
    if outputs:
        output_spec(outputs)  # refuse a bad name before any run
        sizes = tuple(n for n in sizes if n <= EVIDENCE_MAX_N) if _sizes(args) != SWARM_SIZES else (8, 16)
        runs = [
            (n, "shared", 1, 10.0, True, evidence, 0, out, False)
            for n in sizes
            for evidence in (False, True)
            for out in (None, outputs)
        ]
    else:
        runs = [(*c, None, False) for c in configurations(sizes)]
        runs += [(*c, None, True) for c in signed_configurations(sizes)]

    async def run_all() -> list[SwarmBenchRow]:
        rows = []
        for n, mode, processes, rate, share_session, evidence, workers, out, signed in runs:
            row = await run_one(
                n,
                mode,
                frames / rate,
                processes=processes,
                rate_hz=rate,
                share_session=share_session,
                evidence=evidence,
                estimate_workers=workers,
                signed=signed,
                outputs=out,
            )
            print(format_rows([row], bool(outputs)).splitlines()[1], flush=True)
            rows.append(row)
        return rows

    print(
        f"swarm benchmark: paper-like scenario, {frames} frames per run, {os.cpu_count()} cores; procs ="
        f" worker processes (1: every agent in this process); sess = one Zenoh session per agent or per"
        f" process; ew = processes computing the shared estimates (0: the agents' event loop); sig = messages"
        f" signed and verified; rate = frames and ranging rounds per second"
    )
    print(format_rows([], bool(outputs)), flush=True)
    rows = asyncio.run(run_all())
    per_process = []
    if not outputs:
        for n in process_configurations(sizes):
            row, proc = run_processes(n, frames)
            print(format_rows([row]).splitlines()[1], flush=True)
            rows.append(row)
            per_process.append(proc)
    print()
    print(format_rows(rows, bool(outputs)))
    if per_process:
        from sim_harness.bench_processes import format_rows as format_process_rows

        print()
        print(
            "agents one per process (procs = N: one uwb-swarm agent process per robot, evidence over frames "
            "on, fed by one simulated paper-like log replayed from one wall-clock origin; frame ms: median "
            "of the agents' medians / largest p99; agreed: episodes every agent's verdict named at a state "
            "sample)"
        )
        print(format_process_rows(per_process))
    return 0
