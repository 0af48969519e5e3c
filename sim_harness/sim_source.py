"""The ``sim`` range source: a simulated world and radio stepping TDMA rounds, one robot's view of it.

:class:`SimulatedWorld` runs one TDMA round per period over every pair and hands each node the
measurements it initiated. In an in-process swarm (:class:`sim_harness.swarm.Swarm`) all agents share one
world. A standalone agent process builds its own copy of the same seeded scenario
(:meth:`SimulatedSource.standalone`): the world is a pure function of seed and time, and every process
maps the shared wall clock onto the same world time, so separate processes see the same robots moving;
each keeps only its own measurements. (Radio noise is drawn per process, which is what separate radios
would do anyway.)

Importing this module registers the ``sim`` kind in the agent's source registry
(:func:`agent.sources.register_source`); the ``uwb_swarm.sources`` entry point names it, so that
``uwb-swarm agent --source sim`` finds it without the agent importing the harness.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import replace

import numpy as np

from agent.sources import Clock, RangeSource, SourceContext, SourceError, WallClock, register_source
from protocol.types import RangeMeasurement
from sim_harness.scenarios import ScenarioError, build, get_scenario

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


def looped_time(t: float, duration: float) -> float:
    """World time of a scenario of ``duration`` seconds at ``t`` seconds after its start, for a run as long
    as you like: forwards over ``[0, duration]``, then backwards, then forwards again. Robots turn back at
    either end instead of jumping to their start (a jump steps every moving robot's links at once, which
    no robot does); times before 0 mirror the first period."""
    phase = math.fmod(abs(t), 2.0 * duration)
    return phase if phase <= duration else 2.0 * duration - phase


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

        World time is :func:`looped_time` of ``clock.now() - t0``: every process with the same scenario,
        seed and ``t0`` on a shared clock (default: wall clock) sees the same world; past its end the
        scenario plays backwards, then forwards again, so that no robot jumps.

        Raises:
            sim_harness.scenarios.ScenarioError: invalid seed; ValueError: ``node`` is not in the scenario.
        """
        clock = clock if clock is not None else WallClock()
        built = build(scenario, seed)
        duration = float(scenario.duration_s)
        world = SimulatedWorld(
            built.world,
            built.radio,
            clock,
            round_rate_hz=scenario.round_rate_hz,
            world_time=lambda t: looped_time(t - t0, duration),
        )
        source = cls(world, node, drive=True)
        source.noise_sigma = scenario.sigma
        return source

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


def sim_source(arg: str, ctx: SourceContext) -> RangeSource:
    """The ``sim[:SCENARIO]`` source of one agent process: its node's view of the scenario's seeded world.

    ``ctx.options``: ``scenario`` (a :class:`sim_harness.scenarios.Scenario` or a name; default ARG, else
    ``nominal``), ``nodes`` (robots in the world, default the scenario's), ``seed`` (default 0) and ``t0``
    (the wall-clock time of world time zero, default 0).
    """
    scenario = ctx.options.get("scenario") or arg or "nominal"
    if isinstance(scenario, str):
        try:
            scenario = get_scenario(scenario)
        except ScenarioError as exc:
            raise SourceError(str(exc)) from exc
    nodes = ctx.options.get("nodes")
    if nodes is not None:
        scenario = replace(scenario, n_nodes=int(nodes))
    if ctx.node not in scenario.ids:
        raise SourceError(
            f"node {ctx.node!r} is not in scenario {scenario.name} (nodes {', '.join(scenario.ids)})"
        )
    return SimulatedSource.standalone(
        scenario, int(ctx.options.get("seed", 0)), ctx.node, ctx.clock, t0=float(ctx.options.get("t0", 0.0))
    )


register_source("sim", sim_source, "sim")
