"""Where an agent's own range measurements come from, and the clocks that pace them.

A :class:`RangeSource` yields batches of :class:`protocol.types.RangeMeasurement` in the agent's time base
(:class:`Clock`). Implementations:

- :class:`ReplaySource` — the rows of a range log in which the node takes part (or that it initiated),
  paced in real time; ``replay:FILE?at=T&own=1`` plays the log's first row at Unix time ``T`` and only the
  rows the node initiated, so that agents started separately play one log together.
- :class:`agent.serial_source.SerialSource` — a UWB module's range lines on a serial port, read in a thread,
  stamped with :meth:`Clock.now` and yielded per read; ``close()`` releases the port.
- :class:`agent.ros2.source.Ros2RangeSource` — ``sensor_msgs/msg/Range`` topics of a ROS 2 graph over
  rmw_zenoh.
- ``sim`` — one robot's view of a simulated world and radio: :class:`sim_harness.sim_source.SimulatedSource`,
  part of the test harness.

``--source KIND[:ARG]`` names one through a small registry (:func:`open_source`, :func:`register_source`).
``replay`` is registered here; the other kinds through the ``uwb_swarm.sources`` entry-point group: each
entry point names a module that calls :func:`register_source` when imported (``serial``, ``ros2`` and the
harness's ``sim``), and the registry imports them the first time it is asked for a kind it does not know.
So this module imports none of them: the sources depend on the registry, never the other way.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from agent.errors import AgentError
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

    noise_sigma: float | None = None
    """The range noise standard deviation in metres, when the source knows it (a simulated radio); the agent
    command uses it as the estimator's ``--sigma`` when none is given. None: estimated from the data."""

    @abc.abstractmethod
    def measurements(self) -> AsyncIterator[list[RangeMeasurement]]:
        """Batches of measurements in the agent's time base; ends when the source is exhausted."""

    def close(self) -> None:  # noqa: B027 (a no-op default is the right behaviour for most sources)
        """Release what the source holds. Idempotent."""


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


class SourceError(AgentError, ValueError):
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
_PLUGINS_GROUP = "uwb_swarm.sources"
"""Entry-point group of the modules that register further source kinds when imported."""
_plugins_loaded = False


def _load_plugins() -> None:
    """Import the modules of the ``uwb_swarm.sources`` entry points (once); each registers its kinds."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    from importlib.metadata import entry_points

    for entry in sorted(entry_points(group=_PLUGINS_GROUP), key=lambda e: e.name):
        try:
            entry.load()
        except ImportError as exc:  # a kind whose package is not installed is not offered
            log.debug("source plug-in %s not loaded: %s", entry.value, exc)


def register_source(kind: str, factory: SourceFactory, usage: str, *, needs_session: bool = False) -> None:
    """Make ``--source KIND[:ARG]`` open ``factory(ARG, context)``; ``usage`` is shown in errors and help."""
    _SOURCES[kind] = (factory, usage)
    if needs_session:
        _SESSION_SOURCES.add(kind)


def source_kinds() -> dict[str, str]:
    """Every registered kind and its usage."""
    _load_plugins()
    return {kind: usage for kind, (_, usage) in _SOURCES.items()}


def source_kind(spec: str) -> str:
    """The kind of a ``--source`` specification (``ros2`` of ``ros2:^/a/(?P<src>.)...``)."""
    return spec.partition(":")[0]


def needs_session(spec: str) -> bool:
    """Whether the source of ``spec`` subscribes on the agent's Zenoh session."""
    if source_kind(spec) not in _SOURCES:
        _load_plugins()
    return source_kind(spec) in _SESSION_SOURCES


def open_source(spec: str, context: SourceContext) -> RangeSource:
    """The source a ``--source`` specification names.

    Raises:
        SourceError: unknown kind, or the factory refused its argument.
    """
    kind, _, arg = spec.partition(":")
    if kind not in _SOURCES:
        _load_plugins()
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


REPLAY_USAGE = "replay:FILE[?at=UNIX_TIME&own=1&speed=X]"
"""The ``--source`` form of a replayed log (see :func:`parse_replay_spec`)."""


@dataclass(frozen=True)
class ReplaySpec:
    """A ``replay:FILE[?at=T&own=1&speed=X]`` argument: the log, and how the agent plays it."""

    path: str
    at: float | None = None
    """Clock time (Unix seconds) at which the log's first row plays, for every node: agents started
    separately then play one log together. None: the node's first row plays when the agent starts."""
    own: bool = False
    """Only the rows the node initiated (``src``): agents replaying one log together each publish their own
    measurements, so that every range reaches the swarm once."""
    speed: float = 1.0
    """Playback speed factor."""


def parse_replay_spec(arg: str) -> ReplaySpec:
    """Read the argument of ``replay:FILE[?at=UNIX_TIME&own=1&speed=X]`` (the part after ``replay:``).

    Raises:
        SourceError: no file, an unknown option or a bad value.
    """
    from urllib.parse import parse_qsl

    path, _, query = arg.partition("?")
    if not path:
        raise SourceError(f"replay needs a file: {REPLAY_USAGE}")
    try:
        options = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError as exc:  # a malformed query
        raise SourceError(f"replay source {arg!r}: malformed options ({exc}); use {REPLAY_USAGE}") from exc
    values: dict[str, Any] = {}
    for key, value in options:
        if key not in ("at", "own", "speed"):
            raise SourceError(f"replay source {path}: unknown option {key!r} (options: at, own, speed)")
        if key == "own":
            if value not in ("0", "1"):
                raise SourceError(f"replay source {path}: own={value!r} must be 0 or 1")
            values["own"] = value == "1"
            continue
        try:
            number = float(value)
        except ValueError:
            raise SourceError(f"replay source {path}: {key}={value!r} is not a number") from None
        if not math.isfinite(number) or (key == "speed" and number <= 0):
            kind = "a positive number" if key == "speed" else "a finite number"
            raise SourceError(f"replay source {path}: {key}={value!r} must be {kind}")
        values[key] = number
    return ReplaySpec(path, **values)


def _replay_source(arg: str, ctx: SourceContext) -> RangeSource:
    spec = parse_replay_spec(arg)
    if spec.at is None:
        return ReplaySource(spec.path, ctx.node, ctx.clock, speed=spec.speed, own_only=spec.own)
    from protocol.logs import read_ranges

    rows = read_ranges(Path(spec.path)).measurements
    start = min((m.t for m in rows), default=None)
    return ReplaySource(
        spec.path, ctx.node, ctx.clock, origin=spec.at, speed=spec.speed, rows=rows, start=start,
        own_only=spec.own,
    )  # fmt: skip


register_source("replay", _replay_source, REPLAY_USAGE)
