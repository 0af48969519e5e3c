"""N agents in one process over Zenoh on loopback, fed by one simulated world: the ``sim`` and ``demo`` runs.

:class:`Swarm` builds a scenario's world, radio and faults (:func:`sim_harness.scenarios.build`), opens one
:class:`agent.node.Agent` per node (the first listens on an ephemeral loopback port read back from its admin
space, the others connect to it and find each other by gossip; multicast scouting stays off), waits for the
full mesh, and then steps the world in real time: every round, each agent receives the measurements it
initiated, publishes them, and the agents estimate, vote and tally on their own.

Frames with the same inputs (honest agents holding the same ranges) are computed once and shared
(:class:`sim_harness.shared_estimates.SharedEstimates`), so that one process can keep up with many simulated
robots; pass ``share_estimates=False`` to make every agent compute every frame, as it would on its own robot.

Time: every agent and the world use one :class:`agent.sources.MonotonicClock`. The scenario's time zero is
the first round boundary after the mesh is up (:attr:`Swarm.t_start`); the recorded files use the clock's
time base throughout, so ranges, truth, labels and frames line up.

Recording (:meth:`Swarm.write`): ``ranges.csv`` (every measurement of the radio), ``truth.csv`` (true
positions at each round), ``labels.csv`` (faulty nodes at each round), ``meta.json`` (noise, scenario,
seed, reference agent) and ``frames.jsonl``: the frames of the *reference agent* — the lowest-id agent
whose node has no fault in the run — whose ``excluded`` is the swarm's verdict as that agent tallied it at
the frame's time (honest agents receive the same ballots and reach the same verdict, up to message
timing). ``frames-<id>.jsonl`` holds every agent's frames when ``all_frames`` is set.

A swarm can span processes (:mod:`sim_harness.swarm_processes`): every process builds the same seeded world
and runs a :class:`Swarm` of some of the agents, connected to one endpoint (``connect``), waiting for every
agent of the whole swarm (``members``) and starting its world at one shared round boundary
(``start_world(t0)``) on one shared clock. :class:`SwarmRun` holds what both kinds of swarm share: the
analysis of the decisions (:meth:`SwarmRun.outcomes`), the recording (:meth:`SwarmRun.write`) and the
per-agent views of the live table (:meth:`SwarmRun.snapshot`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np
import zenoh

from agent.core import AgentConfig, FrameDone, VerdictReached
from agent.estimation import (
    EstimationError,
    align_rigid,
    aligned_errors,
    fault_observability,
)
from agent.node import Agent, frozen_heap
from agent.recording import McapRecorder
from agent.sources import MonotonicClock
from agent.voting import VotingConfig
from agent.zenoh_config import ZenohOptions, bound_locators, build_config, close_session, open_session
from firmware.faults import GarbageOutput, ReplyTimingFault, fault_labels, fault_nodes
from protocol.codec import DecodeMemo
from protocol.logs import FrameRecord, FrameWriter, natural_key, write_labels, write_range_log, write_truth
from protocol.signing import Roster, Sealer, SigningKey, Verifier, VerifyMemo
from protocol.types import RangeMeasurement
from sim_harness.errors import HarnessError
from sim_harness.estimate_pool import EstimatePool
from sim_harness.scenarios import build
from sim_harness.shared_estimates import SharedEstimates
from sim_harness.shared_session import SharedSession
from sim_harness.sim_source import SimulatedWorld
from sim_harness.swarm_outputs import OutputSet, OutputSpec

log = logging.getLogger(__name__)


PRECOMPUTE_S = 600.0
"""Seconds of robot motion a swarm integrates before its world starts (the rest as the run reaches it)."""


def swarm_agent_config(**fields) -> AgentConfig:
    """An :class:`agent.core.AgentConfig` with ``fields``, and otherwise the ballot hold and re-admission
    the in-process swarms' tests and benchmarks are tuned and measured with: a node stays 3 frames in the
    ballots of per-frame estimators (``suspect_hold_frames=None``) and is re-admitted after 3 clean epochs.
    The agents' own defaults (``uwb-swarm agent``, ``sim``, ``demo``) are 1 frame and 2 epochs."""
    fields.setdefault("suspect_hold_frames", None)
    fields.setdefault("voting", VotingConfig(readmit_after=3))
    return AgentConfig(**fields)


class SwarmError(HarnessError, RuntimeError):
    """The in-process swarm could not be set up (mesh not formed, bad agent list)."""


@dataclass(frozen=True)
class Onset:
    """A fault starting on a node, in the swarm's clock time."""

    node: str
    """The faulty node."""
    t: float
    """Onset time (clock time base)."""
    end: float
    """End of the fault window (clock time base)."""
    bias_m: float
    """Bias of the fault, metres (0 for garbage output)."""


@dataclass(frozen=True)
class Decision:
    """One agent's verdict change."""

    agent: str
    """The agent that closed the epoch."""
    t: float
    """Time of the close (clock time base)."""
    epoch: int
    """The epoch closed."""
    excluded: frozenset[str]
    """Newly excluded nodes."""
    readmitted: frozenset[str]
    """Re-admitted nodes."""


@dataclass(frozen=True)
class OnsetOutcome:
    """How fast the swarm agreed on one fault."""

    onset: Onset
    """The fault."""
    latency_s: float | None
    """Time from onset until every honest agent excluded the node (None: not within the fault window)."""
    latency_frames: int | None
    """Frame slots from the onset up to and including the frame whose epoch made the last honest agent
    exclude the node: 1 means the first frame after the onset already carried the decision."""
    readmit_s: float | None
    """Time from the fault's end until every honest agent re-admitted the node (None: not observed)."""
    observability: float = math.nan
    """How visible the fault is in the ranges, in sigma: :func:`onset_observability` (NaN when unknown)."""

    @property
    def detectable(self) -> bool:
        """The fault leaves at least :data:`DETECTABLE_SIGMA` of residual after a fault-free fit."""
        return self.observability >= DETECTABLE_SIGMA


DETECTABLE_SIGMA = 15.0
"""An onset counts as detectable when the fault leaves at least this many sigma of residual after a
fault-free fit of the true, noise-free ranges over the first 0.4 s of the fault
(:func:`onset_observability`): below it some fault-free geometry explains the biased ranges almost as well
(a node at the edge of the swarm moved outward), and no estimator can tell from one frame."""


def onset_observability(
    world, t: float, node: str, bias_m: float, sigma: float, span_s: float = 0.4, samples: int = 3
) -> float:
    """The smallest :func:`agent.estimation.fault_observability` of a ``bias_m`` bias on ``node`` over the
    true positions of ``world`` at ``samples`` times in ``[t, t + span_s]`` (world time), in sigma."""
    ids = list(world.ids)
    k = ids.index(node)
    worst = math.inf
    for dt in np.linspace(0.0, span_s, samples):
        p = world.positions(t + float(dt))
        xy = np.array([np.asarray(p[i])[:2] for i in ids])
        ranges = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        ranges[k, :] += bias_m
        ranges[:, k] += bias_m
        ranges[k, k] = 0.0
        worst = min(worst, fault_observability(xy, ranges, sigma))
    return worst


@dataclass
class Recording:
    """What a swarm recorded of its run (the contents of :meth:`SwarmRun.write`'s files)."""

    ranges: list[RangeMeasurement] = field(default_factory=list)
    """Every measurement of the radio, in clock time."""
    truth: list[tuple[float, str, float, float]] = field(default_factory=list)
    """``(t, node, x, y)`` true positions at each round start."""
    labels: list[tuple[float, frozenset[str]]] = field(default_factory=list)
    """``(t, faulty nodes)`` at each round start."""
    frames: dict[str, list[FrameRecord]] = field(default_factory=dict)
    """Recorded frames per agent."""


@dataclass(frozen=True)
class AgentSnapshot:
    """One agent's state as the live table shows it."""

    node: str
    """The agent's node."""
    excluded: frozenset[str]
    """The swarm's verdict as this agent tallied it."""
    frames: int
    """Frames run."""
    missed: int
    """Frame slots missed."""
    p99_ms: float
    """99th percentile of its frame compute time, milliseconds."""
    last_record: FrameRecord | None
    """Its latest frame."""
    failure: str | None = None
    """What stopped one of its tasks, if anything."""


async def _tcp_endpoint(session, whose: str) -> str:
    """The TCP locator a session listens on (read back from its admin space), for the others to connect."""
    locators = await asyncio.to_thread(bound_locators, session)
    tcp = [loc for loc in locators if loc.startswith("tcp/")]
    if not tcp:
        raise SwarmError(f"cannot read {whose} listening port (locators: {locators})")
    return tcp[0]


def faulty_nodes_of(faults: Iterable) -> frozenset[str]:
    """Nodes with a node fault (reply timing or garbage output) at some time of the run."""
    return frozenset(
        n for f in faults if isinstance(f, ReplyTimingFault | GarbageOutput) for n in fault_nodes(f)
    )


def reference_agent(agent_ids: Sequence[str], faulty_nodes: frozenset[str]) -> str:
    """The agent whose frames are a swarm's record: the lowest-id agent without a fault (else the first)."""
    ordered = sorted(agent_ids, key=natural_key)
    honest = [a for a in ordered if a not in faulty_nodes]
    return honest[0] if honest else ordered[0]


class SwarmRun:
    """The analysis, recording and live views shared by :class:`Swarm` and a swarm over processes.

    Subclasses set the attributes named in ``__init__`` and implement :meth:`snapshot`,
    :meth:`agent_counters` and :meth:`agent_frame_times`.
    """

    def __init__(
        self, scenario, seed: int, agent_ids: Sequence[str] | None, config: AgentConfig | None
    ) -> None:
        self.scenario = scenario
        self.seed = seed
        self.built = build(scenario, seed)
        ids = tuple(self.built.world.ids)
        chosen = tuple(agent_ids) if agent_ids is not None else ids
        unknown = [a for a in chosen if a not in ids]
        if unknown or not chosen or len(set(chosen)) != len(chosen):
            raise SwarmError(
                f"agent ids must be distinct nodes of the scenario {list(ids)}, got {list(chosen)}"
            )
        self.ids = ids
        """Every node of the world (agents and nodes that only range)."""
        self.agent_ids = tuple(sorted(chosen, key=natural_key))
        """The nodes that run an agent here."""
        self.config = config if config is not None else swarm_agent_config()
        self.faults = tuple(self.built.faults)
        self.faulty_nodes = faulty_nodes_of(self.faults)
        self.reference = reference_agent(self.agent_ids, self.faulty_nodes)
        """The agent whose frames are the swarm's record (lowest-id agent without a fault)."""
        self.decisions: list[Decision] = []
        self.t_start: float | None = None
        """Clock time of the scenario's time zero (set when the world starts)."""
        self.t_end: float | None = None
        self.all_frames = False
        self.clock = MonotonicClock()
        self._rec = Recording()

    # -- views (subclasses) -----------------------------------------------------------------------------

    def snapshot(self) -> dict[str, AgentSnapshot]:
        """The latest known state of every agent, by node."""
        raise NotImplementedError

    def agent_counters(self) -> dict[str, dict[str, int]]:
        """Every agent's event counters, by node."""
        raise NotImplementedError

    def agent_frame_times(self) -> dict[str, tuple[float, ...]]:
        """Every agent's recent frame compute times (milliseconds), by node."""
        raise NotImplementedError

    def _live_agents(self) -> Iterable[str]:
        return self.agent_ids

    # -- time -------------------------------------------------------------------------------------------

    def _world_time(self, t: float) -> float:
        return t - (self.t_start if self.t_start is not None else 0.0)

    def _in_run(self, t: float) -> bool:
        return self.t_start is not None and self.t_start <= t < (
            self.t_end if self.t_end is not None else math.inf
        )

    def _first_round(self, lead_s: float) -> float:
        """The first round boundary at least ``lead_s`` from now (clock time)."""
        rate = self.scenario.round_rate_hz
        return math.ceil((self.clock.now() + lead_s) * rate) / rate

    # -- recording --------------------------------------------------------------------------------------

    def frames(self, node: str | None = None) -> list[FrameRecord]:
        """Recorded frames of ``node`` (default: the reference agent)."""
        return list(self._rec.frames.get(node or self.reference, []))

    def write(self, out_dir: str | Path) -> Path:
        """Write ``ranges.csv``, ``truth.csv``, ``labels.csv``, ``frames.jsonl`` and ``meta.json``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        rec = self._rec
        write_range_log(out / "ranges.csv", rec.ranges)
        write_truth(out / "truth.csv", rec.truth)
        write_labels(out / "labels.csv", rec.labels)
        with FrameWriter(out / "frames.jsonl") as writer:
            for record in self.frames():
                writer.write(record)
        if self.all_frames:
            for node, records in rec.frames.items():
                with FrameWriter(out / f"frames-{node}.jsonl") as writer:
                    for record in records:
                        writer.write(record)
        meta = {
            "scenario": getattr(self.scenario, "name", "custom"),
            "seed": self.seed,
            "sigma": float(self.built.radio.config.range_noise_m),
            "n_nodes": len(self.ids),
            "agents": list(self.agent_ids),
            "reference_agent": self.reference,
            "frames": "swarm verdict as tallied by the reference agent",
            "t_start": self.t_start,
            "duration_s": (self.t_end - self.t_start) if self.t_start is not None and self.t_end else None,
            "faults": [repr(f) for f in self.faults],
        }
        (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
        return out

    # -- analysis ---------------------------------------------------------------------------------------

    def onsets(self) -> list[Onset]:
        """Node faults of the run (reply-timing and garbage output) in clock time, by onset."""
        t0 = self.t_start or 0.0
        out = []
        for f in self.faults:
            if isinstance(f, ReplyTimingFault):
                out.append(Onset(f.node, t0 + f.start_s, t0 + min(f.end_s, 1e9), float(f.bias_m)))
            elif isinstance(f, GarbageOutput):
                out.append(Onset(f.node, t0 + f.start_s, t0 + min(f.end_s, 1e9), 0.0))
        return sorted(out, key=lambda o: o.t)

    def honest_agents(self, t: float | None = None) -> tuple[str, ...]:
        """Agents whose node has no fault at ``t`` (or at any time when None) and that are running."""
        bad = self.faulty_nodes if t is None else fault_labels(self.faults, self._world_time(t))
        live = set(self._live_agents())
        return tuple(a for a in self.agent_ids if a not in bad and a in live)

    def outcomes(self, agents: Sequence[str] | None = None) -> list[OnsetOutcome]:
        """For every onset, how long until all ``agents`` (default: agents never faulty) excluded the
        node, and how long after the fault's end until they all re-admitted it."""
        results = []
        for onset in self.onsets():
            if self.t_end is not None and onset.t >= self.t_end:
                continue
            voters = tuple(agents) if agents is not None else self.honest_agents(onset.t + 1e-6)
            first = self._all_by(voters, onset.node, onset.t, onset.end, excluded=True)
            lat = frames = readmit = None
            if first is not None:
                lat = first.t - onset.t
                cfg = self.config
                frame_t = first.epoch * cfg.epoch_s + cfg.frame_phase_s
                frames = max(1, math.floor((frame_t - onset.t) / cfg.period_s + 1e-9) + 1)
                if self.t_end is not None and onset.end < self.t_end:
                    back = self._all_by(voters, onset.node, onset.end, self.t_end + 1.0, excluded=False)
                    readmit = None if back is None else back.t - onset.end
            seen = (
                onset_observability(
                    self.built.world, self._world_time(onset.t), onset.node, onset.bias_m, self.scenario.sigma
                )
                if onset.bias_m
                else math.nan
            )
            results.append(OnsetOutcome(onset, lat, frames, readmit, seen))
        return results

    def _all_by(
        self, voters: Sequence[str], node: str, since: float, until: float, *, excluded: bool
    ) -> Decision | None:
        """The decision by which every voter had excluded (or re-admitted) ``node`` in ``[since, until]``."""
        last: Decision | None = None
        for voter in voters:
            mine = [
                d
                for d in self.decisions
                if d.agent == voter
                and since <= d.t <= until
                and node in (d.excluded if excluded else d.readmitted)
            ]
            if not mine:
                return None
            earliest = min(mine, key=lambda d: d.t)
            if last is None or earliest.t > last.t:
                last = earliest
        return last

    def position_errors(self, node: str | None = None) -> dict[str, float]:
        """Per-node position error after rigid alignment of ``node``'s latest frame to the truth."""
        view = self.snapshot().get(node or self.reference)
        record = view.last_record if view is not None else None
        if record is None:
            return {}
        return frame_position_errors(record, self.built.world, self.faults, self._world_time(record.t))


def frame_position_errors(record: FrameRecord, world, faults: Sequence, world_t: float) -> dict[str, float]:
    """Per-node position error of a frame after rigid alignment to the truth at world time ``world_t``
    (aligned on the nodes without a fault at that time when there are at least three)."""
    truth = world.positions(world_t)
    names = [n for n in record.positions if n in truth]
    if len(names) < 3:
        return {}
    est = np.array([record.positions[n][:2] for n in names])
    tru = np.array([np.asarray(truth[n])[:2] for n in names])
    bad = fault_labels(faults, world_t)
    honest = [k for k, n in enumerate(names) if n not in bad]
    try:
        if len(honest) >= 3:
            # align on the honest nodes only, then measure every node in that frame
            rot, trans = align_rigid(est[honest], tru[honest])
            errors = np.linalg.norm(est @ rot.T + trans - tru, axis=1)
        else:
            errors = aligned_errors(est, tru)
    except EstimationError:
        return {}
    return {n: float(e) for n, e in zip(names, errors, strict=True)}


class Swarm(SwarmRun):
    """A simulated world and one agent per node (or per chosen node) in this process.

    Args:
        scenario: a :class:`sim_harness.scenarios.Scenario`.
        seed: run seed.
        agent_ids: nodes that run an agent here (default: every node); the others only range, or run their
            agents elsewhere (``members``).
        swarm: swarm name.
        prefix: key prefix.
        config: agent parameters (shared by all agents).
        drop_probability: share of received range reports each agent drops (loss injection).
        record: keep ranges, truth, labels and the reference agent's frames for :meth:`write` and scoring.
        all_frames: record every agent's frames, not only the reference agent's.
        on_decision: called with each :class:`Decision` (any agent) as it happens.
        mesh_timeout_s: how long to wait for the full mesh.
        share_estimates: memoise identical frames across the agents
            (:class:`sim_harness.shared_estimates.SharedEstimates`) and decode each payload once for all of
            them (:class:`protocol.codec.DecodeMemo`); off, every agent computes every frame and decodes
            every message as it would on its own robot.
        clock: the swarm's time base (default: a new :class:`agent.sources.MonotonicClock`); processes
            sharing a swarm pass clocks with one origin.
        connect: an endpoint of an agent elsewhere (another process) that every agent here connects to;
            None: the first agent here listens on an ephemeral loopback port and the others connect to it.
        members: every agent of the swarm, here or elsewhere (default: ``agent_ids``): the mesh is complete
            when every agent here has a session to each of them and sees all of them as members.
        reference: the agent whose frames are the record (default: the lowest-id agent of ``members``
            without a fault); it may run elsewhere.
        share_session: the agents here share one Zenoh session (listening on an ephemeral loopback port,
            or connected to ``connect``) instead of one each: messages between them are routed inside the
            session rather than over loopback TCP, which costs less than half as much per message, and the
            agents subscribe through one :class:`sim_harness.shared_session.SharedSession` (one subscriber
            per key expression for all of them); every agent still declares its own queryable, liveliness
            token and publishers.
        roster: sign every agent's messages and verify every received one against this roster
            (:mod:`protocol.signing`; each agent's key from ``signing_keys``); None: an open swarm. With
            ``share_estimates`` the signatures are verified once per process
            (:class:`protocol.signing.VerifyMemo`); each agent still checks its own replay state.
        signing_keys: node -> its signing key, for every agent here (with ``roster``).
        estimate_workers: with ``share_estimates``, compute the shared estimates (and the frame evidence
            of frames with evidence over frames) in this many worker processes
            (:class:`sim_harness.estimate_pool.EstimatePool`) while the agents' event loop goes on; 0 computes
            them on the loop. Each agent's evidence detector updates on the loop.
        recorder: an :class:`agent.recording.McapRecorder` that gets every measurement of the radio and
            every agent's frames and ballots (the caller closes it).
        outputs: what the agents here also publish (:class:`sim_harness.swarm_outputs.OutputSpec`: every
            agent's ROS 2 topics, a Foxglove view of the reference agent with the true positions when it runs
            here).
    """

    def __init__(
        self,
        scenario,
        seed: int = 0,
        *,
        agent_ids: Sequence[str] | None = None,
        swarm: str = "sim",
        prefix: str = "uwb",
        config: AgentConfig | None = None,
        drop_probability: float = 0.0,
        record: bool = True,
        all_frames: bool = False,
        on_decision: Callable[[Decision], None] | None = None,
        mesh_timeout_s: float = 10.0,
        share_estimates: bool = True,
        clock: MonotonicClock | None = None,
        connect: str | None = None,
        members: Sequence[str] | None = None,
        reference: str | None = None,
        share_session: bool = False,
        estimate_workers: int = 0,
        recorder: McapRecorder | None = None,
        roster: Roster | None = None,
        signing_keys: Mapping[str, SigningKey] | None = None,
        outputs: OutputSpec | None = None,
    ) -> None:
        super().__init__(scenario, seed, agent_ids, config)
        self.recorder = recorder
        """Where every measurement and every agent's frames and ballots are recorded (None: nowhere)."""
        missing = [a for a in self.agent_ids if roster is not None and a not in (signing_keys or {})]
        if missing:
            raise SwarmError(f"a signed swarm needs a signing key for every agent: none for {missing}")
        self.roster = roster
        """The roster every agent verifies against (None: an open swarm)."""
        self.signing_keys = dict(signing_keys or {})
        self.verify_memo = VerifyMemo() if roster is not None and share_estimates else None
        """Signatures verified once for the agents of this process (None: each agent verifies all)."""
        workers = estimate_workers
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
            raise SwarmError(f"estimate_workers must be an integer >= 0, got {estimate_workers!r}")
        if estimate_workers and not share_estimates:
            raise SwarmError("estimate_workers needs share_estimates: the workers fill the shared memo")
        everyone = tuple(members) if members is not None else self.agent_ids
        outside = [a for a in (*self.agent_ids, *everyone) if a not in self.ids]
        if outside or not set(self.agent_ids) <= set(everyone) or len(set(everyone)) != len(everyone):
            raise SwarmError(
                f"members must be distinct nodes of the scenario including every agent here "
                f"{list(self.agent_ids)}, got {list(everyone)}"
            )
        self.members = tuple(sorted(everyone, key=natural_key))
        """Every agent of the swarm, in this process or elsewhere."""
        if reference is not None and reference not in self.members:
            raise SwarmError(f"reference agent {reference!r} is not a member {list(self.members)}")
        self.reference = (
            reference if reference is not None else reference_agent(self.members, self.faulty_nodes)
        )
        self.swarm = swarm
        self.prefix = prefix
        self.drop_probability = drop_probability
        self.record = record
        self.all_frames = all_frames
        self.on_decision = on_decision
        self.mesh_timeout_s = mesh_timeout_s
        self.clock = clock if clock is not None else MonotonicClock()
        self.connect = connect
        self.share_session = share_session
        self.session: zenoh.Session | None = None
        """The session the agents share (``share_session``), else None."""
        self.shared = SharedEstimates() if share_estimates else None
        """The memo shared by the agents' estimators (None when every agent computes its own frames)."""
        self.pool = EstimatePool(self.shared, estimate_workers) if self.shared and estimate_workers else None
        """The worker processes computing the shared estimates (None: computed on the event loop)."""
        self.decoder = DecodeMemo() if share_estimates else None
        """The decoder shared by the agents (None when every agent decodes every message itself)."""
        self.outputs = (
            OutputSet(outputs, reference=self.reference, truth=self.latest_truth) if outputs else None
        )
        """The agents' sinks (None: no outputs)."""
        self.agents: dict[str, Agent] = {}
        self.endpoint: str | None = None
        """The endpoint the agents connect to (the first agent's, or ``connect``): other sessions (queries,
        tests, other processes) connect here."""
        self._world: SimulatedWorld | None = None
        self._world_task: asyncio.Task | None = None
        self.cpu_s = 0.0
        """Process CPU time spent while the world ran (with the estimate workers'), seconds."""
        self.wall_s = 0.0
        """Wall time the world ran, seconds."""

    # -- lifecycle --------------------------------------------------------------------------------------

    async def __aenter__(self) -> Swarm:
        await self.open()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def open(self) -> None:
        """Build the world, open every agent and wait for the full mesh (world not yet running).

        Raises:
            SwarmError: an agent did not start, or the mesh did not form within ``mesh_timeout_s``.
        """
        try:
            await self.start_agents()
            await self.wait_for_mesh()
        except BaseException:
            await self.close()
            raise

    async def start_agents(self) -> None:
        """Build the world and start every agent here (no waiting for the mesh); sets :attr:`endpoint`.

        Raises:
            SwarmError: an agent did not start or the first agent's port cannot be read (agents already
                started stay open: :meth:`close` closes them).
        """
        if self.pool is not None:
            await self.pool.start()
        world = SimulatedWorld(
            self.built.world,
            self.built.radio,
            self.clock,
            round_rate_hz=self.scenario.round_rate_hz,
            world_time=self._world_time,
        )
        self._world = world
        if self.record:
            world.add_observer(self._observe)
        if self.recorder is not None:
            recorder = self.recorder
            world.add_observer(lambda start, positions, measured: recorder.ranges(measured))
        # The world integrates its robots' motion lazily, in chunks (20 s of motion at a time): the first
        # query of a chunk stalls the loop for 0.1-0.3 s on a small machine, long enough for frames to miss
        # their deadlines. Integrate the motion of the run now, before its time zero.
        horizon = getattr(getattr(self.built.world, "config", None), "horizon", math.inf)
        await asyncio.sleep(0)
        self.built.world.positions(min(float(self.scenario.duration_s) + 1.0, PRECOMPUTE_S, horizon))
        if self.share_session:
            await self._start_sharing(world)
            return
        pending = list(self.agent_ids)
        if self.connect is None:
            first = pending.pop(0)
            agent = self._make_agent(first, world, ZenohOptions(adminspace=True))
            try:
                await agent.start()
            except Exception as exc:
                raise SwarmError(f"agent {first} did not start: {exc}") from exc
            self.agents[first] = agent
            assert agent.session is not None
            self.endpoint = await _tcp_endpoint(agent.session, "the first agent's")
        else:
            self.endpoint = self.connect
        await self._start_all(
            [self._make_agent(a, world, ZenohOptions(connect=(self.endpoint,))) for a in pending]
        )

    async def _start_sharing(self, world: SimulatedWorld) -> None:
        options = (
            ZenohOptions(adminspace=True) if self.connect is None else ZenohOptions(connect=(self.connect,))
        )
        try:
            self.session = await asyncio.to_thread(open_session, build_config(options))
        except Exception as exc:
            raise SwarmError(f"cannot open the agents' shared Zenoh session: {exc}") from exc
        if self.connect is None:
            self.endpoint = await _tcp_endpoint(self.session, "the shared session's")
        else:
            self.endpoint = self.connect
        bus = SharedSession(self.session)
        await self._start_all([self._make_agent(a, world, None, session=bus) for a in self.agent_ids])

    async def _start_all(self, agents: list[Agent]) -> None:
        """Start ``agents`` together; the started ones join :attr:`agents` (and are closed with the swarm)
        even when another failed, which raises :class:`SwarmError` naming the first."""
        results = await asyncio.gather(*(a.start() for a in agents), return_exceptions=True)
        failed: list[tuple[Agent, BaseException]] = []
        for a, result in zip(agents, results, strict=True):
            if isinstance(result, BaseException):
                failed.append((a, result))
            else:
                self.agents[a.node] = a
        if failed:
            a, result = failed[0]
            raise SwarmError(f"agent {a.node} did not start: {result}") from result

    def _make_agent(
        self,
        node: str,
        world: SimulatedWorld,
        options: ZenohOptions | None,
        session: SharedSession | None = None,
    ) -> Agent:
        return Agent(
            node,
            self.swarm,
            source=world.source(node),
            zenoh_config=options,
            session=session,
            config=self.config,
            keys_prefix=self.prefix,
            clock=self.clock,
            drop_probability=self.drop_probability,
            seed=int(
                np.random.SeedSequence([self.seed, int.from_bytes(node.encode()[:8], "big")]).generate_state(
                    1
                )[0]
            ),
            on_frame=self._on_frame,
            on_verdict=self._on_verdict,
            estimator=self.shared,
            estimate_pool=self.pool,
            decoder=self.decoder,
            sealer=(
                Sealer(node, self.swarm, self.signing_keys[node], time.time_ns() // 1000)
                if self.roster is not None
                else None
            ),
            verifier=(
                Verifier(self.swarm, self.roster, memo=self.verify_memo) if self.roster is not None else None
            ),
            outputs=self.outputs.sinks_for(node) if self.outputs is not None else (),
        )

    async def wait_for_mesh(self, peers: int | None = None, timeout_s: float | None = None) -> None:
        """Wait until every agent's session has at least ``peers`` peers (default: one per other member)
        and sees every member as a member (with a shared session: default 0 peers, membership only).

        Raises:
            SwarmError: not reached within the timeout.
        """
        if peers is None:
            # with a shared session, seeing a member's liveliness token means a direct link to its session
            # (peers do not route for each other)
            peers = 0 if self.share_session else len(self.members) - 1
        deadline = time.monotonic() + (timeout_s if timeout_s is not None else self.mesh_timeout_s)
        want = frozenset(self.members)
        while True:
            ready = all(a.peers() >= peers and want <= a.core.members for a in self.agents.values())
            if ready:
                return
            if time.monotonic() > deadline:
                counts = {n: (a.peers(), len(a.core.members)) for n, a in self.agents.items()}
                raise SwarmError(
                    f"the Zenoh mesh did not form in time: (peers, members) per agent {counts}, "
                    f"want ({peers}, {len(want)})"
                )
            await asyncio.sleep(0.01)

    def start_world(self, t0: float | None = None) -> None:
        """Start stepping the world at round boundary ``t0`` (clock time; default: the next boundary at
        least 50 ms away), the scenario's time zero."""
        if self._world_task is not None:
            return
        assert self._world is not None
        if t0 is None:
            t0 = self._first_round(0.05)
        self.t_start = t0
        self.t_end = t0 + float(self.scenario.duration_s)
        self._world.start_at(t0)
        self._world_task = asyncio.create_task(self._world.run(until=self.t_end), name="swarm-world")

    async def run(
        self,
        duration_s: float | None = None,
        *,
        on_tick: Callable[[Swarm], None] | None = None,
        tick_s: float = 1.0,
        t0: float | None = None,
    ) -> None:
        """Run the world for ``duration_s`` seconds of scenario time (default: the scenario's duration).

        ``on_tick`` is called every ``tick_s`` seconds (live tables); ``t0`` is the world's start when it is
        not started yet (:meth:`start_world`).

        Raises:
            SwarmError: an agent's task failed.
        """
        self.start_world(t0)
        assert self.t_start is not None
        end = self.t_start + (
            float(duration_s) if duration_s is not None else float(self.scenario.duration_s)
        )
        self.t_end = min(self.t_end or end, end)
        cpu0, wall0 = self._cpu_s(), time.monotonic()
        next_tick = self.clock.now() + tick_s
        try:
            with frozen_heap():
                while self.clock.now() < end + 0.2:
                    failed = [a for a in self.agents.values() if a.failure is not None]
                    if failed:
                        first = failed[0]
                        raise SwarmError(f"agent {first.node} failed: {first.failure!r}") from first.failure
                    await self.clock.sleep_until(min(end + 0.2, next_tick))
                    if self.clock.now() >= next_tick:
                        next_tick += tick_s
                        if on_tick is not None:
                            on_tick(self)
        finally:
            self.cpu_s += self._cpu_s() - cpu0
            self.wall_s += time.monotonic() - wall0

    def _cpu_s(self) -> float:
        """Process time of this process and of the estimate workers' computations so far, seconds."""
        return time.process_time() + (self.pool.cpu_s if self.pool is not None else 0.0)

    async def close(self) -> None:
        """Stop the world and every agent; every session is closed."""
        task, self._world_task = self._world_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        agents = list(self.agents.values())
        try:
            await asyncio.gather(*(a.close() for a in agents), return_exceptions=True)
        finally:
            session, self.session = self.session, None
            if session is not None:
                await asyncio.to_thread(close_session, session)
            if self.pool is not None:
                await self.pool.close()
            if self.outputs is not None:
                self.outputs.close()

    # -- recording --------------------------------------------------------------------------------------

    def _observe(self, start: float, positions, measured) -> None:
        if not self._in_run(start):
            return
        rec = self._rec
        rec.ranges.extend(measured)
        for node in self.ids:
            p = positions[node]
            rec.truth.append((start, node, float(p[0]), float(p[1])))
        rec.labels.append((start, fault_labels(self.faults, self._world_time(start))))

    def _on_frame(self, agent: Agent, done: FrameDone) -> None:
        if self.recorder is not None:
            self.recorder.agent_frame(agent, done)
        if not self._in_run(done.t):
            return
        if (self.record and agent.node == self.reference) or self.all_frames:
            self._rec.frames.setdefault(agent.node, []).append(done.record)

    def _on_verdict(self, agent: Agent, reached: VerdictReached) -> None:
        v = reached.verdict
        if not (v.newly_excluded or v.readmitted):
            return
        decision = Decision(agent.node, reached.t, v.epoch, v.newly_excluded, v.readmitted)
        self.decisions.append(decision)
        if self.on_decision is not None:
            self.on_decision(decision)

    @property
    def recording(self) -> Recording:
        """What was recorded so far."""
        return self._rec

    def latest_truth(self) -> tuple[dict[str, tuple[float, float]], frozenset[str]] | None:
        """The true positions of the latest recorded round and the nodes faulty then (None before the
        first round, or when not recording). Safe to call from another thread."""
        rec = self._rec
        rows, labels = rec.truth[-len(self.ids) :], rec.labels[-1:]
        if len(rows) < len(self.ids) or not labels or len({r[0] for r in rows}) != 1:
            return None
        return {node: (x, y) for _, node, x, y in rows}, labels[0][1]

    # -- views ------------------------------------------------------------------------------------------

    def _live_agents(self) -> Iterable[str]:
        return self.agents

    def snapshot(self) -> dict[str, AgentSnapshot]:
        """The state of every agent in this process, by node."""
        out = {}
        for node, agent in self.agents.items():
            core = agent.core
            c = core.counters
            out[node] = AgentSnapshot(
                node=node,
                excluded=core.excluded,
                frames=c.get("frames", 0),
                missed=c.get("frames.missed", 0),
                p99_ms=core.frame_stats().get("p99", 0.0),
                last_record=core.last_record,
                failure=None if agent.failure is None else repr(agent.failure),
            )
        return out

    def agent_counters(self) -> dict[str, dict[str, int]]:
        """Every agent's event counters, by node."""
        return {node: agent.core.counters for node, agent in self.agents.items()}

    def agent_frame_times(self) -> dict[str, tuple[float, ...]]:
        """Every agent's recent frame compute times (milliseconds), by node."""
        return {node: agent.core.frame_times_ms() for node, agent in self.agents.items()}

    def position_errors(self, node: str | None = None) -> dict[str, float]:
        """Per-node position error after rigid alignment of ``node``'s latest frame to the truth."""
        agent = self.agents.get(node or self.reference)
        if agent is None or agent.core.last_record is None:
            return {}
        record = agent.core.last_record
        return frame_position_errors(record, self.built.world, self.faults, self._world_time(record.t))


# ------------------------------------------------------------------------------------------ live table


class LiveTable:
    """Prints the swarm's state: redrawn in place on a terminal, as periodic lines otherwise.

    Works on any :class:`SwarmRun` (a :class:`Swarm` or a swarm over processes), from its
    :meth:`SwarmRun.snapshot`.
    """

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None, line_every_s: float = 5.0):
        self.stream = stream if stream is not None else sys.stdout
        self.tty = self.stream.isatty() if tty is None else tty
        self.line_every_s = line_every_s
        self._last_line = -math.inf
        self._drawn = 0

    def render(self, swarm: SwarmRun) -> str:
        """The table as text."""
        now = swarm.clock.now()
        t = now - (swarm.t_start or 0.0)
        views = swarm.snapshot()
        ref = views.get(swarm.reference)
        truth = (
            fault_labels(swarm.faults, swarm._world_time(now)) if swarm.t_start is not None else frozenset()
        )
        verdict = sorted(ref.excluded, key=natural_key) if ref else []
        errors = swarm.position_errors()
        record = ref.last_record if ref else None
        lines = [
            f"t={t:6.1f} s  swarm verdict (agent {swarm.reference}): {','.join(verdict) or '-'}   "
            f"faulty now: {','.join(sorted(truth, key=natural_key)) or '-'}",
            f"{'node':>5} {'agent':>5} {'err m':>6} {'score':>7} {'excl by':>7} {'frames':>6} {'p99 ms':>6} "
            f"{'missed':>6}",
        ]
        n_agents = len(views)
        for node in swarm.ids:
            view = views.get(node)
            votes = sum(1 for v in views.values() if node in v.excluded)
            err = errors.get(node)
            score = record.scores.get(node) if record else None
            mark = "*" if node in truth else " "
            if view is not None:
                tail = f"{view.frames:>6} {view.p99_ms:>6.1f} {view.missed:>6}"
            else:
                tail = f"{'-':>6} {'-':>6} {'-':>6}"
            lines.append(
                f"{node:>4}{mark} {'yes' if view else 'no':>5} "
                f"{(f'{err:.2f}' if err is not None else '-'):>6} "
                f"{(f'{score:.1f}' if score is not None else '-'):>7} {f'{votes}/{n_agents}':>7} {tail}"
            )
        return "\n".join(lines)

    def __call__(self, swarm: SwarmRun) -> None:
        if self.tty:
            text = self.render(swarm)
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self.stream.write(text + "\n")
            self._drawn = text.count("\n") + 1
            self.stream.flush()
            return
        now = swarm.clock.now()
        if now - self._last_line < self.line_every_s:
            return
        self._last_line = now
        views = swarm.snapshot()
        ref = views.get(swarm.reference)
        errors = swarm.position_errors()
        honest = [e for n, e in errors.items() if n not in (ref.excluded if ref else ())]
        rmse = math.sqrt(sum(e * e for e in honest) / len(honest)) if honest else float("nan")
        verdict = ",".join(sorted(ref.excluded, key=natural_key)) if ref else "-"
        frames = min((v.frames for v in views.values()), default=0)
        print(
            f"t={now - (swarm.t_start or 0.0):6.1f} s  verdict={verdict or '-'}  rmse={rmse:.2f} m  "
            f"frames/agent>={frames}",
            file=self.stream,
            flush=True,
        )

    def forget(self) -> None:
        """The next redraw starts below whatever was printed since."""
        self._drawn = 0


def format_decision(swarm: SwarmRun, d: Decision) -> str:
    """One line for a verdict change of the reference agent."""
    t = d.t - (swarm.t_start or 0.0)
    truth = fault_labels(swarm.faults, swarm._world_time(d.t))
    parts = []
    if d.excluded:
        parts.append(f"excluded {','.join(sorted(d.excluded, key=natural_key))}")
    if d.readmitted:
        parts.append(f"re-admitted {','.join(sorted(d.readmitted, key=natural_key))}")
    return (
        f"t={t:6.2f} s  swarm {' and '.join(parts)} (epoch {d.epoch}, agent {d.agent}); "
        f"faulty now: {','.join(sorted(truth, key=natural_key)) or 'none'}"
    )


def scenario_for_agents(scenario, n_agents: int | None):
    """The scenario with at least ``n_agents`` nodes (grown when it has fewer)."""
    if n_agents is None or n_agents <= scenario.n_nodes:
        return scenario
    return replace(scenario, n_nodes=n_agents)
