"""The swarm over a recorded log: ``uwb-swarm sim --source replay:FILE`` runs one agent per node of a range
log (CSV, ROS 2 bag or MCAP) in this process, over Zenoh on loopback as ``sim`` does, each agent publishing
only the measurements its node initiated (the log's ``src``), at log speed or ``speed`` times faster.

Time: the agents share one :class:`agent.sources.MonotonicClock`. Once the mesh is up, log time ``t0`` (the
log's first row) plays at clock time ``origin`` and log time ``t`` at ``origin + (t - t0) / speed``: each
agent's :class:`agent.sources.ReplaySource` re-stamps its rows so. The agents keep their real-time
schedule (10 frames a second of wall time), so at ``speed`` X a frame and the range age limit cover X times
as much of the log. What is written is mapped back to log time (``t0 + (t - origin) * speed``), so that
the frames line up with the log's ground truth.

:meth:`LogSwarm.write` writes ``ranges.csv`` (the log's rows as played), ``truth.csv`` when the log has
ground truth (a ``truth.csv`` beside a CSV log, or the motion-capture pose topics of a bag), the
``labels.csv`` beside a CSV log (a simulated run's faults), ``meta.json`` and ``frames.jsonl``: the frames
of the reference agent (the lowest id), whose ``excluded`` is the swarm's verdict as it tallied it, for
``uwb-swarm score``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import shutil
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from agent.core import AgentConfig, FrameDone, VerdictReached
from agent.node import Agent, frozen_heap
from agent.recording import RecordedSource
from agent.sources import MonotonicClock, RangeSource, ReplaySource
from agent.zenoh_config import ZenohOptions, build_config, close_session, open_session
from protocol.codec import DecodeMemo
from protocol.logs import (
    DEFAULT_RANGE_TOPIC,
    FrameRecord,
    FrameWriter,
    LogError,
    RangeLog,
    Truth,
    natural_key,
    read_ranges,
    read_rosbag_truth,
    read_truth,
    write_range_log,
    write_truth,
)
from protocol.types import RangeMeasurement
from sim_harness.shared_estimates import SharedEstimates
from sim_harness.shared_session import SharedSession
from sim_harness.swarm import Decision, SwarmError, _tcp_endpoint, swarm_agent_config

log = logging.getLogger(__name__)

START_LEAD_S = 0.3
"""Clock seconds between the mesh being up and the log's first row."""


class _Held(RangeSource):
    """A source that yields nothing until the swarm starts the log (``go``)."""

    def __init__(self, inner: ReplaySource, go: asyncio.Event) -> None:
        self.inner = inner
        self.go = go

    async def measurements(self):
        await self.go.wait()
        async for batch in self.inner.measurements():
            yield batch

    def close(self) -> None:
        self.inner.close()


def read_log_truth(path: Path) -> Truth | None:
    """The ground truth that comes with a log: ``truth.csv`` beside a CSV log, or a bag's motion-capture
    pose topics (:data:`protocol.logs.DEFAULT_POSE_TOPIC`); None when there is none."""
    if path.is_file() and path.suffix.lower() == ".csv":
        beside = path.with_name("truth.csv")
        return read_truth(beside) if beside.is_file() and beside != path else None
    try:
        return read_rosbag_truth(path)
    except LogError:
        return None


def log_window(rlog: RangeLog, duration_s: float | None) -> tuple[RangeMeasurement, ...]:
    """The log's rows within ``duration_s`` of its first (all when None)."""
    rows = rlog.measurements
    if duration_s is None:
        return tuple(rows)
    t0 = rlog.t_span[0]
    return tuple(m for m in rows if m.t - t0 <= duration_s)


class LogSwarm:
    """One agent per node of a recorded range log, in this process, over Zenoh on loopback.

    Args:
        path: the log (:func:`protocol.logs.read_ranges`: ``ranges.csv``, a ROS 2 bag, an MCAP file).
        config: agent parameters (shared by all agents).
        swarm: swarm name.
        prefix: key prefix.
        speed: playback speed (> 0).
        duration_s: play only this much of the log (seconds of log time from its first row).
        topic: range topic pattern of a bag (default the TIERS layout).
        all_frames: keep every agent's frames, not only the reference agent's.
        on_decision: called with each :class:`sim_harness.swarm.Decision` (any agent).
        share_estimates: frames with the same inputs computed once
        (:class:`sim_harness.shared_estimates.SharedEstimates`).
        share_session: the agents share one Zenoh session (:class:`sim_harness.shared_session.SharedSession`).
        mesh_timeout_s: how long to wait for the full mesh.
        recorder: an :class:`agent.recording.McapRecorder` for every agent's own ranges, frames and ballots.

    Raises:
        protocol.logs.LogError: the log cannot be read; SwarmError: bad speed or too few nodes.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        config: AgentConfig | None = None,
        swarm: str = "replay",
        prefix: str = "uwb",
        speed: float = 1.0,
        duration_s: float | None = None,
        topic: str | None = None,
        all_frames: bool = False,
        on_decision: Callable[[Decision], None] | None = None,
        share_estimates: bool = True,
        share_session: bool = False,
        mesh_timeout_s: float = 10.0,
        recorder=None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise SwarmError(f"speed must be a positive number, got {speed!r}")
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
            raise SwarmError(f"duration must be a positive number of seconds, got {duration_s!r}")
        self.path = Path(path)
        self.log = read_ranges(self.path, topic or DEFAULT_RANGE_TOPIC)
        self.rows = log_window(self.log, duration_s)
        self.ids = tuple(sorted({n for m in self.rows for n in (m.src, m.dst)}, key=natural_key))
        if len(self.ids) < 3:
            raise SwarmError(f"{self.path}: {len(self.ids)} nodes; a swarm needs at least 3")
        self.t0 = self.rows[0].t
        self.t_last = max(m.t for m in self.rows)
        self.truth = read_log_truth(self.path)
        self.config = config if config is not None else swarm_agent_config()
        self.swarm = swarm
        self.prefix = prefix
        self.speed = float(speed)
        self.all_frames = all_frames
        self.on_decision = on_decision
        self.share_session = share_session
        self.mesh_timeout_s = mesh_timeout_s
        self.recorder = recorder
        self.reference = self.ids[0]
        """The agent whose frames are the record (the lowest id)."""
        self.clock = MonotonicClock()
        self.shared = SharedEstimates() if share_estimates else None
        self.decoder = DecodeMemo() if share_estimates else None
        self.agents: dict[str, Agent] = {}
        self.sources: dict[str, ReplaySource] = {}
        self.session = None
        self.origin: float | None = None
        """Clock time at which the log's first row played (set by :meth:`run`)."""
        self.decisions: list[Decision] = []
        self.frames: dict[str, list[FrameRecord]] = {}
        self._go = asyncio.Event()

    # -- time -------------------------------------------------------------------------------------------

    def log_time(self, t: float) -> float:
        """The log time that clock time ``t`` plays."""
        assert self.origin is not None
        return self.t0 + (t - self.origin) * self.speed

    @property
    def published(self) -> dict[str, int]:
        """Rows each agent publishes (the ones its node initiated)."""
        return {node: len(source) for node, source in self.sources.items()}

    # -- lifecycle --------------------------------------------------------------------------------------

    async def __aenter__(self) -> LogSwarm:
        await self.open()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def open(self) -> None:
        """Start one agent per node and wait for the full mesh (the log not yet playing).

        Raises:
            SwarmError: an agent did not start, or the mesh did not form in time.
        """
        try:
            await self._start()
            await self._wait_for_mesh()
        except BaseException:
            await self.close()
            raise

    def _make_agent(self, node: str, options: ZenohOptions | None, session=None) -> Agent:
        source = ReplaySource(
            self.path, node, self.clock, speed=self.speed, rows=self.rows, start=self.t0, own_only=True
        )
        self.sources[node] = source
        held: RangeSource = _Held(source, self._go)
        if self.recorder is not None:
            held = RecordedSource(held, self.recorder.ranges)
        return Agent(
            node,
            self.swarm,
            source=held,
            zenoh_config=options,
            session=session,
            config=self.config,
            keys_prefix=self.prefix,
            clock=self.clock,
            on_frame=self._on_frame,
            on_verdict=self._on_verdict,
            estimator=self.shared,
            decoder=self.decoder,
        )

    async def _start(self) -> None:
        pending = list(self.ids)
        if self.share_session:
            try:
                self.session = await asyncio.to_thread(open_session, build_config(ZenohOptions()))
            except Exception as exc:
                raise SwarmError(f"cannot open the agents' shared Zenoh session: {exc}") from exc
            bus = SharedSession(self.session)
            agents = [self._make_agent(n, None, bus) for n in pending]
        else:
            first = self._make_agent(pending.pop(0), ZenohOptions(adminspace=True))
            try:
                await first.start()
            except Exception as exc:
                raise SwarmError(f"agent {first.node} did not start: {exc}") from exc
            self.agents[first.node] = first
            endpoint = await _tcp_endpoint(first.session, "the first agent's")
            agents = [self._make_agent(n, ZenohOptions(connect=(endpoint,))) for n in pending]
        results = await asyncio.gather(*(a.start() for a in agents), return_exceptions=True)
        for agent, result in zip(agents, results, strict=True):
            if isinstance(result, BaseException):
                raise SwarmError(f"agent {agent.node} did not start: {result}") from result
            self.agents[agent.node] = agent

    async def _wait_for_mesh(self) -> None:
        peers = 0 if self.share_session else len(self.ids) - 1
        want = frozenset(self.ids)
        deadline = time.monotonic() + self.mesh_timeout_s
        while not all(a.peers() >= peers and want <= a.core.members for a in self.agents.values()):
            if time.monotonic() > deadline:
                counts = {n: (a.peers(), len(a.core.members)) for n, a in self.agents.items()}
                raise SwarmError(f"the Zenoh mesh did not form in time: (peers, members) per agent {counts}")
            await asyncio.sleep(0.01)

    async def run(self, *, on_tick: Callable[[LogSwarm], None] | None = None, tick_s: float = 1.0) -> None:
        """Play the log into the agents and return after its last row (and the frame that follows it).

        Raises:
            SwarmError: an agent's task failed.
        """
        self.origin = self.clock.now() + START_LEAD_S
        for source in self.sources.values():
            source.origin = self.origin
        self._go.set()
        end = self.origin + (self.t_last - self.t0) / self.speed + 2 * self.config.period_s
        next_tick = self.clock.now() + tick_s
        with frozen_heap():
            while self.clock.now() < end:
                failed = [a for a in self.agents.values() if a.failure is not None]
                if failed:
                    raise SwarmError(f"agent {failed[0].node} failed: {failed[0].failure!r}") from failed[
                        0
                    ].failure
                await self.clock.sleep_until(min(end, next_tick))
                if self.clock.now() >= next_tick:
                    next_tick += tick_s
                    if on_tick is not None:
                        on_tick(self)

    async def close(self) -> None:
        """Stop every agent; every session is closed."""
        agents = list(self.agents.values())
        try:
            await asyncio.gather(*(a.close() for a in agents), return_exceptions=True)
        finally:
            session, self.session = self.session, None
            if session is not None:
                await asyncio.to_thread(close_session, session)

    # -- what the agents do -----------------------------------------------------------------------------

    def _playing(self, t: float) -> bool:
        """Clock time ``t`` is within the log (from its first row to its last)."""
        return self.origin is not None and self.origin <= t and self.log_time(t) <= self.t_last

    def _on_frame(self, agent: Agent, done: FrameDone) -> None:
        if self.recorder is not None:
            self.recorder.agent_frame(agent, done)
        if not self._playing(done.t):
            return
        if agent.node == self.reference or self.all_frames:
            self.frames.setdefault(agent.node, []).append(replace(done.record, t=self.log_time(done.t)))

    def _on_verdict(self, agent: Agent, reached: VerdictReached) -> None:
        v = reached.verdict
        if not (v.newly_excluded or v.readmitted) or not self._playing(reached.t):
            return
        decision = Decision(agent.node, self.log_time(reached.t), v.epoch, v.newly_excluded, v.readmitted)
        self.decisions.append(decision)
        if self.on_decision is not None:
            self.on_decision(decision)

    # -- results ----------------------------------------------------------------------------------------

    def excluded_frames(self, node: str | None = None) -> Counter[str]:
        """Frames of ``node`` (default: the reference agent) in which each node was excluded by the swarm."""
        counts: Counter[str] = Counter()
        for record in self.frames.get(node or self.reference, []):
            counts.update(record.excluded)
        return counts

    def agent_counters(self) -> dict[str, dict[str, int]]:
        """Every agent's event counters, by node."""
        return {node: agent.core.counters for node, agent in self.agents.items()}

    def write(self, out_dir: str | Path, *, sigma: float | None = None) -> Path:
        """Write ``ranges.csv``, ``truth.csv`` (when the log has ground truth), ``frames.jsonl`` (and with
        ``all_frames`` every agent's ``frames-<id>.jsonl``) and ``meta.json``, in log time."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_range_log(out / "ranges.csv", self.rows)
        if self.truth is not None:
            write_truth(out / "truth.csv", self.truth)
        labels = self.path.with_name("labels.csv")
        if (
            self.path.suffix.lower() == ".csv"
            and labels.is_file()
            and labels.resolve() != (out / "labels.csv").resolve()
        ):
            shutil.copyfile(labels, out / "labels.csv")  # a simulated run's fault labels, for score
        with FrameWriter(out / "frames.jsonl") as writer:
            for record in self.frames.get(self.reference, []):
                writer.write(record)
        if self.all_frames:
            for node, records in self.frames.items():
                with FrameWriter(out / f"frames-{node}.jsonl") as writer:
                    for record in records:
                        writer.write(record)
        meta = {
            "source": str(self.path),
            "speed": self.speed,
            "n_nodes": len(self.ids),
            "agents": list(self.ids),
            "published_rows": self.published,
            "reference_agent": self.reference,
            "frames": "swarm verdict as tallied by the reference agent, in log time",
            "t_start": self.t0,
            "duration_s": self.t_last - self.t0,
        }
        if sigma is not None:
            meta["sigma"] = sigma
        (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        return out


def format_tick(swarm: LogSwarm) -> str:
    """One status line of a log swarm: log time, the reference agent's verdict, frames per agent."""
    if swarm.origin is None:
        return ""
    now = swarm.clock.now()
    ref = swarm.agents.get(swarm.reference)
    verdict = ",".join(sorted(ref.core.excluded, key=natural_key)) if ref is not None else "-"
    frames = min((a.core.counters.get("frames", 0) for a in swarm.agents.values()), default=0)
    missed = sum(a.core.counters.get("frames.missed", 0) for a in swarm.agents.values())
    played = max(0.0, min(swarm.log_time(now), swarm.t_last) - swarm.t0)
    return (
        f"log t={played:6.1f} of {swarm.t_last - swarm.t0:.1f} s  verdict={verdict or '-'}  "
        f"frames/agent>={frames}  missed={missed}"
    )


async def run_log_swarm(swarm: LogSwarm, stop: asyncio.Event, *, print_every_s: float = 5.0) -> bool:
    """Run ``swarm`` until the log ends or ``stop`` is set, printing a status line every few seconds;
    True when it ran to the end."""
    last = [-math.inf]

    def tick(s: LogSwarm) -> None:
        if s.clock.now() - last[0] >= print_every_s:
            last[0] = s.clock.now()
            print(format_tick(s), flush=True)

    run = asyncio.create_task(swarm.run(on_tick=tick))
    stopper = asyncio.create_task(stop.wait())
    await asyncio.wait({run, stopper}, return_when=asyncio.FIRST_COMPLETED)
    stopper.cancel()
    finished = run.done()
    if not finished:
        run.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await run
    return finished


def summary_lines(swarm: LogSwarm) -> list[str]:
    """What the swarm agreed on: exclusions per node (frames of the reference agent) and verdict changes."""
    frames = swarm.frames.get(swarm.reference, [])
    counts = sorted(swarm.excluded_frames().items(), key=lambda item: natural_key(item[0]))
    changes = []
    for d in swarm.decisions[:8]:
        what = [f"+{','.join(sorted(d.excluded))}"] if d.excluded else []
        what += [f"-{','.join(sorted(d.readmitted))}"] if d.readmitted else []
        changes.append(f"agent {d.agent} {' '.join(what)} at {d.t - swarm.t0:.1f} s")
    more = ", ..." if len(swarm.decisions) > 8 else ""
    return [
        f"{len(frames)} frames of agent {swarm.reference}; swarm-excluded node-frames: "
        + (", ".join(f"{n}: {c}" for n, c in counts) or "none"),
        f"verdict changes (all agents): {len(swarm.decisions)}"
        + (f" ({'; '.join(changes)}{more})" if changes else ""),
        "rows published per agent: " + ", ".join(f"{n}: {c}" for n, c in swarm.published.items()),
    ]
