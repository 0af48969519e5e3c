"""Where an agent's own range measurements come from, and the clocks that pace them.

A :class:`RangeSource` yields batches of :class:`protocol.types.RangeMeasurement` in the agent's time base
(:class:`Clock`). Implementations:

- :class:`SimulatedSource` — one robot's view of a simulated world and radio (:class:`SimulatedWorld`). In
  an in-process swarm all agents share one world: it runs one TDMA round per period over every pair and
  hands each agent the measurements it initiated. A standalone agent process builds its own copy of the
  same seeded scenario (:meth:`SimulatedSource.standalone`): the world is a pure function of seed and
  time, and every process maps the shared wall clock onto the same world time, so separate processes see
  the same robots moving; each keeps only its own measurements. (Radio noise is drawn per process, which is
  what separate radios would do anyway.)
- :class:`ReplaySource` — the rows of a range log in which the node takes part (or that it initiated),
  paced in real time.
- :class:`agent.serial_source.SerialSource` — a UWB module's range lines on a serial port, read in a thread,
  stamped with :meth:`Clock.now` and yielded per read; ``close()`` releases the port.
- :class:`agent.ros2.source.Ros2RangeSource` — ``sensor_msgs/msg/Range`` topics of a ROS 2 graph over
  rmw_zenoh.

``--source KIND[:ARG]`` names one through a small registry (:func:`open_source`, :func:`register_source`).
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from protocol.types import RangeMeasurement

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------ clocks


class Clock(Protocol):
    """A time base shared by the agents of a swarm."""

    def now(self) -> float:
        """Current time, seconds."""
        ...

    async def sleep_until(self, t: float) -> None:
        """Return at (or just after) time ``t``."""
        ...


class WallClock:
    """Unix time: shared by every process on a host, and by NTP-synchronised robots."""

    def now(self) -> float:
        """Seconds since the Unix epoch."""
        return time.time()

    async def sleep_until(self, t: float) -> None:
        """Sleep until time ``t`` (always yields to the loop, even when ``t`` has passed)."""
        await asyncio.sleep(max(0.0, t - time.time()))


class MonotonicClock:
    """Seconds since a chosen origin on the monotonic clock: the in-process swarm's simulated time."""

    def __init__(self, origin: float | None = None) -> None:
        """Args:
        origin: ``time.monotonic()`` value that is time zero (default: now).
        """
        self.origin = time.monotonic() if origin is None else origin

    def now(self) -> float:
        """Seconds since the origin."""
        return time.monotonic() - self.origin

    async def sleep_until(self, t: float) -> None:
        """Sleep until time ``t`` (always yields to the loop, even when ``t`` has passed)."""
        await asyncio.sleep(max(0.0, t - self.now()))


# ----------------------------------------------------------------------------------------------- sources


class RangeSource(abc.ABC):
    """An agent's own ranging results, in batches (one per ranging round or per read)."""

    @abc.abstractmethod
    def measurements(self) -> AsyncIterator[list[RangeMeasurement]]:
        """Batches of measurements in the agent's time base; ends when the source is exhausted."""

    def close(self) -> None:  # noqa: B027 (a no-op default is the right behaviour for most sources)
        """Release what the source holds. Idempotent."""


RoundObserver = Callable[[float, Mapping[str, np.ndarray], Sequence[RangeMeasurement]], None]
"""Called after each simulated round with its start time (agent time base), the true positions at that
time and every measurement of the round."""


class SimulatedWorld:
    """A simulated world and radio stepping TDMA rounds on a clock, handing each node its measurements.

    Round ``k`` covers ``[k / rate, (k + 1) / rate)`` of clock time and is delivered at its end. The world
    is queried at ``world_time(t)``; measurement times are converted back to the clock's time base.
    """

    def __init__(
        self,
        world,
        radio,
        clock: Clock,
        *,
        round_rate_hz: float,
        world_time: Callable[[float], float] | None = None,
        queue_rounds: int = 8,
    ) -> None:
        """Args:
        world: a :class:`sim_harness.world.World` (``positions(t)``).
        radio: a :class:`firmware.radio.SimulatedRadio` over the world's nodes.
        clock: the time base.
        round_rate_hz: rounds per second.
        world_time: maps clock time to world time (default: the same).
        queue_rounds: rounds buffered per node before the oldest is dropped (a stalled agent).
        """
        if not (math.isfinite(round_rate_hz) and round_rate_hz > 0):
            raise ValueError(f"round_rate_hz must be positive, got {round_rate_hz!r}")
        self.world = world
        self.radio = radio
        self.clock = clock
        self.rate = float(round_rate_hz)
        self.world_time = world_time if world_time is not None else (lambda t: t)
        self._queue_rounds = queue_rounds
        self._queues: dict[str, asyncio.Queue[list[RangeMeasurement]]] = {}
        self._observers: list[RoundObserver] = []
        self._next_round: int | None = None
        self.rounds = 0
        """Rounds run so far."""
        self.dropped_rounds = 0
        """Per-node round batches dropped because the node's queue was full."""

    @property
    def ids(self) -> tuple[str, ...]:
        """Node ids of the radio network."""
        return tuple(self.radio.ids)

    def source(self, node: str) -> SimulatedSource:
        """The source of ``node``'s measurements (driven by :meth:`run` or :meth:`step` elsewhere)."""
        return SimulatedSource(self, node)

    def add_observer(self, observer: RoundObserver) -> None:
        """Call ``observer`` after every round (recording, live tables)."""
        self._observers.append(observer)

    def _queue(self, node: str) -> asyncio.Queue[list[RangeMeasurement]]:
        if node not in self.radio.ids:
            raise ValueError(f"node {node!r} is not in the simulated radio network {list(self.radio.ids)}")
        return self._queues.setdefault(node, asyncio.Queue(maxsize=self._queue_rounds))

    def start_at(self, t: float) -> None:
        """Make the first round start at the first round boundary at or after ``t``."""
        self._next_round = math.ceil(t * self.rate - 1e-9)

    async def step(self) -> float:
        """Wait for the end of the next round, run it and deliver it; returns the round's start time."""
        if self._next_round is None:
            self.start_at(self.clock.now())
        k = self._next_round
        assert k is not None
        self._next_round = k + 1
        start, end = k / self.rate, (k + 1) / self.rate
        await self.clock.sleep_until(end)
        self.deliver(start)
        return start

    def deliver(self, start: float) -> list[RangeMeasurement]:
        """Run the round starting at clock time ``start`` now and hand its measurements out."""
        wt = self.world_time(start)
        positions = self.world.positions(wt)
        measured = self.radio.ranging_round(wt, positions, stamp_shift=start - wt)
        self.rounds += 1
        per_node: dict[str, list[RangeMeasurement]] = {}
        for m in measured:
            per_node.setdefault(m.src, []).append(m)
        for node, queue in self._queues.items():
            batch = per_node.get(node)
            if not batch:
                continue
            if queue.full():
                queue.get_nowait()
                self.dropped_rounds += 1
            queue.put_nowait(batch)
        for observer in self._observers:
            observer(start, positions, measured)
        return measured

    async def run(self, until: float | None = None) -> None:
        """Step rounds until clock time ``until`` (forever when None)."""
        while True:
            if until is not None and self._next_round is not None and self._next_round / self.rate >= until:
                return
            await self.step()


class SimulatedSource(RangeSource):
    """One node's measurements from a :class:`SimulatedWorld` (the rounds it initiated)."""

    def __init__(self, world: SimulatedWorld, node: str, *, drive: bool = False) -> None:
        """Args:
        world: the simulated world.
        node: this node's id.
        drive: step the world from this source (a standalone agent owning its world) instead of waiting
            for rounds driven elsewhere (an in-process swarm).
        """
        self.world = world
        self.node = node
        self.drive = drive
        self._queue = world._queue(node)
        self._closed = False

    @classmethod
    def standalone(cls, scenario, seed: int, node: str, clock: Clock | None = None, *, t0: float = 0.0):
        """A source owning its own copy of a named scenario's world and radio, for one agent process.

        World time is ``(clock.now() - t0) mod scenario.duration_s``: every process with the same scenario,
        seed and ``t0`` on a shared clock (default: wall clock) sees the same world; the scenario repeats.

        Raises:
            sim_harness.scenarios.ScenarioError: invalid seed; ValueError: ``node`` is not in the scenario.
        """
        from sim_harness.scenarios import build

        clock = clock if clock is not None else WallClock()
        built = build(scenario, seed)
        duration = float(scenario.duration_s)
        world = SimulatedWorld(
            built.world,
            built.radio,
            clock,
            round_rate_hz=scenario.round_rate_hz,
            world_time=lambda t: (t - t0) % duration,
        )
        return cls(world, node, drive=True)

    async def measurements(self) -> AsyncIterator[list[RangeMeasurement]]:
        """This node's measurements of each round, at the end of the round."""
        while not self._closed:
            if self.drive:
                await self.world.step()
                while not self._queue.empty():
                    yield self._queue.get_nowait()
            else:
                yield await self._queue.get()

    def close(self) -> None:
        """Stop yielding."""
        self._closed = True


class ReplaySource(RangeSource):
    """The measurements of a range log in which ``node_id`` is ``src`` or ``dst``, paced in real time.

    Log time ``t`` plays at clock time ``origin + (t - t_first) / speed`` and is re-stamped so; batches are
    yielded every ``batch_s`` of clock time. The iterator ends after the last row.
    """

    def __init__(
        self,
        path: str | Path,
        node_id: str,
        clock: Clock | None = None,
        *,
        origin: float | None = None,
        speed: float = 1.0,
        batch_s: float = 0.1,
        rows: Iterable[RangeMeasurement] | None = None,
        start: float | None = None,
        own_only: bool = False,
    ) -> None:
        """Args:
        path: ``ranges.csv`` or a ROS 2 bag (:func:`protocol.logs.read_ranges`).
        node_id: the replaying node.
        clock: time base (default wall clock).
        origin: clock time at which log time ``start`` plays (default: when iteration starts).
        speed: playback speed factor (> 0).
        batch_s: clock seconds per yielded batch (> 0).
        rows: measurements to use instead of reading ``path`` (already loaded logs).
        start: the log time that plays at ``origin`` (default: the node's first row); agents replaying one
            log together pass the log's first time.
        own_only: only the rows the node initiated (``src``), as each agent of a swarm replaying one log
            publishes its own measurements; the node may then have none (the iterator ends at once).

        Raises:
            protocol.logs.LogError: the log cannot be read; ValueError: bad speed or batch length, or the
                node takes part in no row.
        """
        if not (speed > 0 and batch_s > 0):
            raise ValueError(f"speed and batch_s must be positive, got {speed!r}, {batch_s!r}")
        if rows is None:
            from protocol.logs import read_ranges

            rows = read_ranges(Path(path)).measurements
        rows = list(rows)
        mine = sorted(
            (m for m in rows if (m.src == node_id if own_only else node_id in (m.src, m.dst))),
            key=lambda m: m.t,
        )
        if not mine and not (own_only and any(node_id == m.dst for m in rows)):
            raise ValueError(f"node {node_id!r} takes part in no measurement of {path}")
        self.path = str(path)
        self.node = node_id
        self.clock = clock if clock is not None else WallClock()
        self.origin = origin
        self.speed = speed
        self.batch_s = batch_s
        self.start = start
        self._rows = mine
        self._closed = False

    def __len__(self) -> int:
        return len(self._rows)

    async def measurements(self) -> AsyncIterator[list[RangeMeasurement]]:
        """Batches of the node's rows as their (re-stamped) time comes."""
        origin = self.origin if self.origin is not None else self.clock.now()
        if not self._rows:
            return
        t_first = self.start if self.start is not None else self._rows[0].t
        index = 0
        total = len(self._rows)
        while index < total and not self._closed:
            now = self.clock.now()
            batch: list[RangeMeasurement] = []
            while index < total:
                m = self._rows[index]
                t = origin + (m.t - t_first) / self.speed
                if t > now:
                    break
                batch.append(RangeMeasurement(t, m.src, m.dst, m.range_m))
                index += 1
            if batch:
                yield batch
            if index < total:
                await self.clock.sleep_until(now + self.batch_s)
        log.info("replay of %s for node %s finished (%d rows)", self.path, self.node, total)

    def close(self) -> None:
        """Stop yielding."""
        self._closed = True


# ---------------------------------------------------------------------------------------------- registry


class SourceError(ValueError):
    """A ``--source`` specification that cannot be opened (unknown kind, bad argument, missing file)."""


@dataclass(frozen=True)
class SourceContext:
    """What a source factory may use besides its own argument."""

    node: str
    """The agent's node id."""
    clock: Clock
    """The agent's time base."""
    session: Any = None
    """The agent's open Zenoh session, for sources that subscribe (ROS 2), or None."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Further settings by name (``scenario``, ``seed``, ``t0`` of the simulated source; ``ros_domain``,
    ``ros_node`` of the ROS 2 source)."""


SourceFactory = Callable[[str, SourceContext], RangeSource]
"""``(argument after the colon, context) -> source``; raises :class:`SourceError`."""

_SOURCES: dict[str, tuple[SourceFactory, str]] = {}
_SESSION_SOURCES: set[str] = set()


def register_source(kind: str, factory: SourceFactory, usage: str, *, needs_session: bool = False) -> None:
    """Make ``--source KIND[:ARG]`` open ``factory(ARG, context)``; ``usage`` is shown in errors and help."""
    _SOURCES[kind] = (factory, usage)
    if needs_session:
        _SESSION_SOURCES.add(kind)


def source_kinds() -> dict[str, str]:
    """Every registered kind and its usage."""
    return {kind: usage for kind, (_, usage) in _SOURCES.items()}


def source_kind(spec: str) -> str:
    """The kind of a ``--source`` specification (``ros2`` of ``ros2:^/a/(?P<src>.)...``)."""
    return spec.partition(":")[0]


def needs_session(spec: str) -> bool:
    """Whether the source of ``spec`` subscribes on the agent's Zenoh session."""
    return source_kind(spec) in _SESSION_SOURCES


def open_source(spec: str, context: SourceContext) -> RangeSource:
    """The source a ``--source`` specification names.

    Raises:
        SourceError: unknown kind, or the factory refused its argument.
    """
    kind, _, arg = spec.partition(":")
    entry = _SOURCES.get(kind)
    if entry is None:
        kinds = ", ".join(source_kinds().values())
        raise SourceError(f"unknown source {spec!r}: use {kinds}")
    factory, _ = entry
    try:
        return factory(arg, context)
    except SourceError:
        raise
    except (ValueError, OSError) as exc:  # LogError, ScenarioError and bad patterns are ValueErrors
        raise SourceError(f"source {spec!r}: {exc}") from exc


def _sim_source(arg: str, ctx: SourceContext) -> RangeSource:
    from sim_harness.scenarios import get_scenario

    scenario = ctx.options.get("scenario") or get_scenario(arg or "nominal")
    if ctx.node not in scenario.ids:
        raise SourceError(
            f"node {ctx.node!r} is not in scenario {scenario.name} (nodes {', '.join(scenario.ids)})"
        )
    return SimulatedSource.standalone(
        scenario, int(ctx.options.get("seed", 0)), ctx.node, ctx.clock, t0=float(ctx.options.get("t0", 0.0))
    )


def _replay_source(arg: str, ctx: SourceContext) -> RangeSource:
    if not arg:
        raise SourceError("replay needs a file: replay:FILE")
    return ReplaySource(arg, ctx.node, ctx.clock)


def _ros2_source(arg: str, ctx: SourceContext) -> RangeSource:
    from agent.ros2.source import Ros2RangeSource
    from protocol.logs import DEFAULT_RANGE_TOPIC

    if ctx.session is None:
        raise SourceError("the ros2 source needs the agent's Zenoh session")
    return Ros2RangeSource(
        ctx.session,
        ctx.node,
        ctx.clock,
        domain=int(ctx.options.get("ros_domain", 0)),
        topic_pattern=arg or DEFAULT_RANGE_TOPIC,
        ros_node=ctx.options.get("ros_node"),
    )


def _serial_source(arg: str, ctx: SourceContext) -> RangeSource:
    from agent.serial_source import SerialSource, SerialSourceError, SerialSpec

    try:
        return SerialSource(SerialSpec.parse(f"serial:{arg}"), ctx.node, ctx.clock)
    except SerialSourceError as exc:
        raise SourceError(str(exc)) from exc


register_source("sim", _sim_source, "sim")
register_source("replay", _replay_source, "replay:FILE")
register_source("serial", _serial_source, "serial:PORT[?baud=115200&format=NAME]")
register_source("ros2", _ros2_source, "ros2[:REGEX]", needs_session=True)
